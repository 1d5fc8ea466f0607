"""The reference firmware in C (see firmware/README.md); `firmware.build` compiles its core for this host."""
