"""No change of behaviour: short seeded runs give, bit for bit, the parameters, buffers, statistics
and random states recorded with the code they were pinned on (``tests/make_pinned_fixture.py``,
commit in the fixture), and the models that code saved load into the right class, with the same
parameters and actions, and train on exactly as they did then.

The comparison is exact, so it holds only on the platform that wrote a fixture (same torch and
numpy, same CPU and kernels: :func:`pinned_behaviour.platform_key`). ``behaviour.json`` is the
platform the code was pinned on; ``behaviour-<platform>.json`` another platform's values, recorded
there with a commit that gives ``behaviour.json``'s on its own. On a platform with no fixture the
tests skip and say why, and how to add one.
"""

from __future__ import annotations

import pinned_behaviour as pinned
import pytest
import torch as th

th.set_num_threads(1)

HERE = pinned.platform_key()
FIXTURES = pinned.fixtures()
FIXTURE = (pinned.fixture_for(HERE) or (None, None))[1]


@pytest.fixture(autouse=True)
def same_platform():
    if FIXTURE is None:
        there = "; ".join(str(f["platform"]) for f in FIXTURES.values())
        pytest.skip(
            f"no fixture for this platform ({HERE}; pinned on: {there}): exact float results differ across platforms. "
            "To pin this one, run `python tests/make_pinned_fixture.py --add-platform` with a commit that passes on a pinned platform"
        )


@pytest.mark.parametrize("name", sorted(pinned.RUNS))
def test_seeded_run_is_bit_identical_to_the_pinned_one(name):
    diff = pinned.differences(FIXTURE["runs"][name], pinned.run(name))
    assert not diff, f"{len(diff)} differences, e.g.:\n" + "\n".join(diff[:20])


@pytest.mark.parametrize("kind", sorted(pinned.SAVED_MODELS))
def test_models_saved_by_the_pinned_code_load_and_train_on_identically(kind):
    diff = pinned.differences(FIXTURE["saved_models"][kind], pinned.loaded_fingerprint(kind))
    assert not diff, f"{len(diff)} differences, e.g.:\n" + "\n".join(diff[:20])
