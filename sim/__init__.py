"""Simulated robot software components with real, injectable failures, and their measurement."""
