"""Data files shipped with langocc: the paper vocabulary (vocabulary.yaml) and prompt templates."""
