# Sourced by tools/run-*: creates the venv and installs the project with its test extras
# when pyproject.toml is newer than the last install.
# PSN_OLDEST=1 selects .venv-oldest instead, where every direct dependency is pinned to its floor
# in pyproject.toml (tools/_floor_pins.py) and the indirect ones are the newest those allow.
if [ "${PSN_OLDEST:-0}" = 1 ]; then
    VENV="${PSN_VENV:-$PWD/.venv-oldest}"
else
    VENV="${PSN_VENV:-$PWD/.venv}"
fi
if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
    "$VENV/bin/python" -m pip install -q --upgrade pip
fi
stamp="$VENV/.psn-installed"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    if [ "${PSN_OLDEST:-0}" = 1 ]; then
        "$VENV/bin/python" tools/_floor_pins.py pyproject.toml >"$VENV/floor-pins.txt"
        "$VENV/bin/python" -m pip install -q -c "$VENV/floor-pins.txt" -e ".[test]"
    else
        "$VENV/bin/python" -m pip install -q -e ".[test]"
    fi
    touch "$stamp"
fi
export PATH="$VENV/bin:$PATH"
