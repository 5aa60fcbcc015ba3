"""Write tests/fixtures/pinned/: the fingerprints of the pinned runs and two saved models.

``python tests/make_pinned_fixture.py`` pins the behaviour: run it only with the code that the behaviour
is pinned on; it writes ``behaviour.json`` and the saved models, and ``tests/test_behaviour_pinned.py``
then checks later code against them.

``python tests/make_pinned_fixture.py --add-platform`` records the same runs on another platform (exact
float results differ across CPUs and libraries), into ``behaviour-<platform>.json``, loading the saved
models that are there: run it with a commit whose tests pass on a platform pinned already, so that the
new file holds the pinned behaviour as this platform computes it.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import pinned_behaviour as pinned  # noqa: E402


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--add-platform",
        action="store_true",
        help="record this platform's values beside behaviour.json (the saved models are loaded, not rewritten)",
    )
    args = parser.parse_args(argv)
    key = pinned.platform_key()
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=False).stdout.strip()
    fixture: dict = {"pinned_on_commit": commit, "platform": key}
    if args.add_platform:
        known = pinned.fixture_for(key)
        if known:
            raise SystemExit(f"this platform is pinned already, in {known[0]}")
        path = pinned.platform_fixture_path(key)
        if path.exists():
            # The file name holds only part of the key: never overwrite another platform's values.
            raise SystemExit(f"{path} holds another platform's values; rename one of the two files first")
        reference = json.loads(pinned.FIXTURE.read_text())
        fixture["reference"] = (
            f"{pinned.FIXTURE.name} (pinned on {reference['pinned_on_commit']}, platform {reference['platform']}); "
            f"these are its runs as computed here by {commit}"
        )
        written = str(path)
    else:
        path = pinned.FIXTURE
        written = f"{path} and {', '.join(str(p) for p in pinned.SAVED_MODELS.values())}"
    pinned.FIXTURE_DIR.mkdir(parents=True, exist_ok=True)
    fixture["runs"] = {name: pinned.run(name) for name in pinned.RUNS}
    if not args.add_platform:
        for kind, source in pinned.SAVED_FROM.items():
            pinned.trained(source).save(pinned.SAVED_MODELS[kind])
    fixture["saved_models"] = {kind: pinned.loaded_fingerprint(kind) for kind in pinned.SAVED_FROM}
    path.write_text(json.dumps(fixture, indent=1, sort_keys=True) + "\n")
    print(f"wrote {written}")


if __name__ == "__main__":
    main()
