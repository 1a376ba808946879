"""whirl: tools."""
