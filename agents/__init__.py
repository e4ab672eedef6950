"""Processes that take part in the swarm: agent daemon, launcher, monitor."""
