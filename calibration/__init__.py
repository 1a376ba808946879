"""whirl: calibration."""
