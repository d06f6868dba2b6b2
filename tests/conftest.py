"""Session-wide fixtures. Helpers that tests import live in support.py."""
