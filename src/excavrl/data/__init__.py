"""Demonstration data: episode records, Minari datasets, collection, import, extraction."""
