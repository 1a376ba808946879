"""whirl: learning."""
