"""Print pip constraints that pin every direct dependency to its floor in pyproject.toml.

Reads ``[project] dependencies`` and the ``test`` extra, and writes one ``name==version`` line
each: ``name>=X`` pins ``X``, ``name==A.B.*`` pins ``A.B.0`` and ``name==X`` stays ``X``. Any
other form of requirement is an error, so a floor cannot silently go untested. Used by
``tools/run-tests --oldest`` as ``pip install -c <this output> -e '.[test]'``: the direct
dependencies install at their floors, the indirect ones at the newest versions those allow.
"""

from __future__ import annotations

import re
import sys
import tomllib
from pathlib import Path

_REQUIREMENT = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*(>=|==)\s*([0-9][0-9A-Za-z.]*?)(\.\*)?\s*$")


def floor_pin(requirement: str) -> str:
    """``'numpy>=2.0'`` -> ``'numpy==2.0'``; ``'rerun-sdk==0.41.*'`` -> ``'rerun-sdk==0.41.0'``."""
    match = _REQUIREMENT.match(requirement)
    if match is None:
        raise ValueError(
            f"cannot pin {requirement!r} to a floor: write it as 'name>=X' or 'name==X' or 'name==X.*'"
        )
    name, operator, version, wildcard = match.groups()
    if operator == ">=" and wildcard:
        raise ValueError(f"cannot pin {requirement!r}: '>=' takes no wildcard")
    return f"{name}=={version}.0" if wildcard else f"{name}=={version}"


def floor_pins(pyproject: Path) -> list[str]:
    """The ``==`` pins for the project's dependencies and its ``test`` extra, in file order."""
    project = tomllib.loads(pyproject.read_text())["project"]
    requirements = list(project["dependencies"]) + list(project["optional-dependencies"]["test"])
    return [floor_pin(requirement) for requirement in requirements]


def main(argv: list[str]) -> int:
    path = Path(argv[1]) if len(argv) > 1 else Path("pyproject.toml")
    try:
        pins = floor_pins(path)
    except ValueError as error:
        print(f"{argv[0]}: {error}", file=sys.stderr)
        return 2
    print("\n".join(pins))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
