"""Simulated environments. Importing this package must not start a renderer."""
