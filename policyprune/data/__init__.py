"""Demonstration data: replay-buffer loading, sequence sampling, normalisation."""
