"""Deployment helpers: Zenoh router, certificates, access control."""
