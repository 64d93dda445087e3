"""JACK audio I/O for the ANC loop: the audio node and the JACK plant."""
