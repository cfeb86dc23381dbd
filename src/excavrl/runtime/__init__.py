"""Plumbing every layer shares: worker pools with progress bars, provenance, atomic writes."""
