"""Transports: everything that touches the network. Bad input is counted and dropped here."""
