"""Formats shared between stages."""
