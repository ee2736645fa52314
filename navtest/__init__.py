"""navtest shared package: wire schema, key expressions, Zenoh configuration, trial file,
local frame, and log/recording I/O. Nothing here imports a component."""

__version__ = "0.1.0"
