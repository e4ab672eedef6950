"""``python -m agents.agent``: the same as ``swarm agent``."""

from agents.agent.cli import main

raise SystemExit(main())
