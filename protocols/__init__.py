"""Wire contracts shared by every process: the CAN DBC and codec, E2E protection,
bus factory, rig and DAQ wire formats, crash-safe records, and the common error root
and config loader that the command-line tools share."""
