"""whirl: teleop."""
