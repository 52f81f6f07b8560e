"""rdlmpc.agents."""
