# Sourced by tools/run-*: creates .venv and installs the project with its test extras
# when pyproject.toml is newer than the last install.
VENV="${PSN_VENV:-$PWD/.venv}"
if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
    "$VENV/bin/python" -m pip install -q --upgrade pip
fi
stamp="$VENV/.psn-installed"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    "$VENV/bin/python" -m pip install -q -e ".[test]"
    touch "$stamp"
fi
export PATH="$VENV/bin:$PATH"
