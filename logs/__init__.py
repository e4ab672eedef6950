"""Recordings: MCAP recorder, replay and report."""
