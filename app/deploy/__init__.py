"""Deployment files lisc renders: the reverse proxy in front of several workers."""
