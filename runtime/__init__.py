"""What every process of the project uses that is not a wire contract: the config loader,
structured logging, command-line helpers, the CAN bus factory and loopback bridge, and the
real-time setup. It may import the contract package (``protocols``), never the reverse."""
