"""Evaluation protocol (SPEC §10): fixed banks, the harness, MAUC and timing."""
