"""Reports: figures (matplotlib Figures) and HTML."""
