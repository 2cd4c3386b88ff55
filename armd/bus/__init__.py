"""Serial servo buses: protocol codecs (pure), the bus client, the emulator."""
