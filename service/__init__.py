"""Keepout's doors: the HTTP API, its job queue and storage, and the command line."""
