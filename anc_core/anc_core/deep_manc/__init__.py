"""Deep MANC: a fixed multichannel CRN controller (torch)."""
