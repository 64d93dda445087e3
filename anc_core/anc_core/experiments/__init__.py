"""Reproductions of the paper's figures; each writes a PNG and a CSV/JSON table."""
