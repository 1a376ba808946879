"""whirl: retarget."""
