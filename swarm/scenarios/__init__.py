"""Scenario TOML files shipped as package data (loaded by name)."""
