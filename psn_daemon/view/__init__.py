"""``psn-daemon view``: the rerun view of one or more daemons, as its own process.

It subscribes to what the daemons publish on Zenoh (:mod:`psn_daemon.publish.encoding`,
:mod:`.live`) and draws it with :mod:`psn_daemon.viz` (one entity subtree per device) into an
.rrd file, a gRPC server for ``rerun --connect``, a native viewer or the web viewer. The offline
commands (replay, experiments) write their .rrd through the same drawing code (:mod:`.offline`).
"""
