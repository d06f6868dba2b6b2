"""JSON Schemas of the paper's hand and controller frames (package data)."""
