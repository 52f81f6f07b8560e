"""rdlmpc.launch."""
