"""Write tests/fixtures/pinned/: the fingerprints of the pinned runs and two saved models.

Run it only with the code that the behaviour is pinned on (``python tests/make_pinned_fixture.py``);
``tests/test_behaviour_pinned.py`` then checks later code against what it wrote.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import pinned_behaviour as pinned  # noqa: E402


def main() -> None:
    pinned.FIXTURE_DIR.mkdir(parents=True, exist_ok=True)
    runs = {name: pinned.run(name) for name in pinned.RUNS}
    for kind, source in pinned.SAVED_FROM.items():
        pinned.trained(source).save(pinned.SAVED_MODELS[kind])
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=False).stdout.strip()
    fixture = {
        "pinned_on_commit": commit,
        "platform": pinned.platform_key(),
        "runs": runs,
        "saved_models": {kind: pinned.loaded_fingerprint(kind) for kind in pinned.SAVED_FROM},
    }
    pinned.FIXTURE.write_text(json.dumps(fixture, indent=1, sort_keys=True) + "\n")
    print(f"wrote {pinned.FIXTURE} and {', '.join(str(p) for p in pinned.SAVED_MODELS.values())}")


if __name__ == "__main__":
    main()
