"""navtest component."""
