"""Worked examples, as scenarios."""
