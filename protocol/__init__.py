"""rdlmpc.protocol."""
