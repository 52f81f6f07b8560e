"""rdlmpc.plant."""
