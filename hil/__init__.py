"""The serial side: protocol (framing and messages), link (pyserial), emulator (the twin
behind a serial port), host (the PC side of the paper), session record and replay, and the
HIL commands of `twin`. `hil.protocol` imports nothing of ours; the rest builds on `twin`.
"""
