"""The daemon: the pure frame-to-estimate :class:`~psn_daemon.daemon.pipeline.Pipeline` (shared by
the live loop and replay), the board handshake, the real-time loop with reconnects, health,
the status socket and systemd notification."""
