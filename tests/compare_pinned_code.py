"""Run the pinned runs with another checkout's package code and compare them with this platform's fixture.

A fixture for a new platform is recorded with a later commit (``make_pinned_fixture.py --add-platform``);
``python tests/compare_pinned_code.py CHECKOUT``, with ``CHECKOUT`` a work tree of the commit that
``behaviour.json`` was pinned on (``git worktree add /tmp/pinned <pinned_on_commit>``), checks that the
pinned code itself gives that fixture's values on this platform: the runs and models of this harness
(``tests/pinned_behaviour.py``), the package of ``CHECKOUT``. Prints one line per run and exits with 1
when anything differs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkout", type=Path, help="a work tree whose sb3_causaldyna and sb3_causaldyna_envs are run")
    args = parser.parse_args(argv)
    checkout = args.checkout.resolve()
    if not (checkout / "sb3_causaldyna" / "__init__.py").is_file():
        parser.error(f"checkout={str(checkout)!r} holds no sb3_causaldyna package")
    # Before any import of the package: the checkout's code, this harness and its fixtures.
    sys.path[:0] = [str(checkout), str(HERE)]
    import pinned_behaviour as pinned
    import torch as th

    import sb3_causaldyna

    th.set_num_threads(1)
    package = Path(sb3_causaldyna.__file__).resolve()
    if checkout not in package.parents:
        raise SystemExit(f"sb3_causaldyna was imported from {package}, not from {checkout}")
    key = pinned.platform_key()
    found = pinned.fixture_for(key)
    if found is None:
        raise SystemExit(f"no fixture for this platform ({key})")
    path, fixture = found
    print(f"package code of {checkout}; fixture {path.name} (recorded by {fixture['pinned_on_commit']})")
    differing = 0
    for name in sorted(pinned.RUNS):
        diff = pinned.differences(fixture["runs"][name], pinned.run(name))
        print(f"run {name}: {len(diff)} differences" + "".join(f"\n  {d}" for d in diff[:5]))
        differing += bool(diff)
    for kind in sorted(pinned.SAVED_FROM):
        diff = pinned.differences(fixture["saved_models"][kind], pinned.loaded_fingerprint(kind))
        print(f"saved {kind} model: {len(diff)} differences" + "".join(f"\n  {d}" for d in diff[:5]))
        differing += bool(diff)
    print("identical" if not differing else f"{differing} of them differ")
    return 1 if differing else 0


if __name__ == "__main__":
    sys.exit(main())
