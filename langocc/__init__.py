"""LangOcc: self-supervised open-vocabulary occupancy estimation via volume rendering."""

__version__ = "0.1.0"
