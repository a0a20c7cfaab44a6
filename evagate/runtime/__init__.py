"""Plumbing every command shares: atomic writes and locks, safe file reads, compiled-function
caches, freed memory returned, progress, provenance."""
