"""Publishing for observers on Eclipse Zenoh: the encodings (:mod:`.encoding`, pure) and the
session (:mod:`.session`). The sink that publishes is :mod:`psn_daemon.sinks.zenoh_sink`."""
