"""Command line: ``psn-daemon <command>``; each command is a thin module in this package."""
