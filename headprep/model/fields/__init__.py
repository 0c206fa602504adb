"""Canonical-space fields of GANHead (stage 1: occupancy)."""
