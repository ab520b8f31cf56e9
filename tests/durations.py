"""Refresh tests/durations.json (each test's seconds, setup and teardown included) from a
pytest log run with --durations=0: ``python tests/durations.py LOG``. The suite orders its
work by it (tests/conftest.py): the longest first, so that both cores finish together."""

import json
import re
import sys
from collections import defaultdict
from pathlib import Path

LINE = re.compile(r"^([0-9.]+)s (?:call|setup|teardown)\s+(\S+)")


def main(log: str) -> None:
    took = defaultdict(float)
    for line in Path(log).read_text(errors="replace").splitlines():
        m = LINE.match(line.strip())
        if m:
            took[m.group(2)] += float(m.group(1))
    out = Path(__file__).with_name("durations.json")
    out.write_text(json.dumps({k: round(v, 1) for k, v in sorted(took.items()) if v >= 0.5}, indent=0) + "\n")
    print(f"{out}: {len(took)} tests, {sum(took.values()):.0f} s")


if __name__ == "__main__":
    main(sys.argv[1])
