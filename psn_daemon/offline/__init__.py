"""Offline I/O and runs: signals/estimates CSV (:mod:`.signals_csv`), offline estimation
(:mod:`.estimate`) and the MCAP log reader (:mod:`.mcap_log`). No maths here beyond wiring."""
