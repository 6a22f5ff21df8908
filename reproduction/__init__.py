"""Statistics and helpers for the reproduction report."""
