"""Receiver log and trajectory readers: bytes in, FixArray out."""
