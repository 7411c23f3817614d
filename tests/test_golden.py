"""Golden outputs: every output of every shipped scenario and family, pinned per version.

The rule (Gymnasium's): a change that alters any output of a shipped scenario or family file
(``envs/*_vN.json``) for the same seed and actions bumps that file's version. The ``_v0`` files
are pinned as of release 0.2.0 (0.1.0 was never published, so no result outside this
repository refers to an earlier ``_v0``; see ``CHANGELOG.md``).

For each shipped scenario, and for 3 seeds of each family (the layout ``sample_scenario``
draws), under each action mode (``replace``, ``residual``, ``steer``), a ``BatchEnv`` of one
env (``max_cycles`` 150, so that an episode's end, its statistics and the autoreset are pinned
too) is reset with seed 0 and stepped 300 times with a deterministic action sequence made from
integer arithmetic alone (no library's random stream). Each output of the
core's schema is hashed (SHA-256 of its bytes over the reset and the 300 steps, little-endian)
and compared with ``tests/golden/outputs.json``, one entry per file x mode x output name, so
that a new output is a new entry and leaves the others as they are.

A failure names the file, the mode and the output whose hash changed. If the change is meant:
give the file a new version (``_v0`` -> ``_v1``, with a CHANGELOG line), then regenerate with
the explicit command (the test never rewrites the file itself)::

    python tests/test_golden.py --update          # every entry
    python tests/test_golden.py --add-missing     # only entries not stored yet (a new output)

The hashes are of float bits, and those depend on the platform's libm: IEEE arithmetic and
``sqrt`` are correctly rounded everywhere, but ``exp``, ``ln``, ``sin`` and ``cos`` (the matrix
exponential's scaling, the steer mode's turn, the diffusion's decays) may differ in the last bit
between glibc, musl and macOS. They are stored for x86-64 Linux with glibc, where CI runs, and
the test is skipped elsewhere.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import sys

import numpy as np
import pytest

import formation_gym as fg

HERE = os.path.dirname(os.path.abspath(__file__))
ENVS = os.path.join(HERE, "..", "envs")
STORE = os.path.join(HERE, "golden", "outputs.json")
STEPS = 300
MAX_CYCLES = 150
SEEDS = (0, 1, 2)
MODES = ("replace", "residual", "steer")
# Each action is held for HOLD steps, a scale below 1 keeps most episodes off the obstacles.
HOLD = 5
SCALE = 0.5
REGENERATE = "python tests/test_golden.py --update"
PLATFORM = sys.platform == "linux" and platform.machine() == "x86_64" and platform.libc_ver()[0] == "glibc"


def shipped() -> list[tuple[str, bool]]:
    """(name, is_family) of every file in envs/."""
    out = []
    for f in sorted(os.listdir(ENVS)):
        if f.endswith(".json"):
            with open(os.path.join(ENVS, f), encoding="utf-8") as fh:
                out.append((f[: -len(".json")], "family" in json.load(fh)))
    return out


def sources() -> list[str]:
    """The keys of the store: a scenario's name, or ``family#seed``."""
    return [f"{n}#{s}" if fam else n for n, fam in shipped() for s in (SEEDS if fam else (None,))]


def file_of(source: str) -> str:
    return f"envs/{source.split('#')[0]}.json"


def _mix(x: int) -> int:
    """splitmix64's finaliser: a fixed integer function, the same everywhere."""
    x = (x + 0x9E3779B97F4A7C15) & 0xFFFFFFFFFFFFFFFF
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    return x ^ (x >> 31)


def actions(t: int, k: int) -> np.ndarray:
    """The action at step t, (1, k, 2): held HOLD steps, each component a multiple of 2^-20 in
    [-SCALE, SCALE] (exact in binary)."""
    a = np.empty((1, k, 2))
    for i in range(k):
        for c in range(2):
            u = _mix((t // HOLD) * 1_000_003 + i * 2 + c) >> 44  # 20 bits
            a[0, i, c] = SCALE * (u / 2.0**19 - 1.0)
    return a


def scenario_of(source: str):
    name, _, seed = source.partition("#")
    return fg.sample_scenario(name, int(seed)) if seed else fg.load_scenario(name)


def hashes(source: str, mode: str) -> dict[str, str]:
    """SHA-256 (first 16 hex digits) of each output over the reset and STEPS steps."""
    env = fg.BatchEnv(scenario_of(source), 1, num_threads=1, mode=mode, max_cycles=MAX_CYCLES)
    env.reset(seed=0)
    out = env.outputs
    h = {name: hashlib.sha256() for name in out}

    def feed():
        for name, arr in out.items():
            h[name].update(np.ascontiguousarray(arr).astype(arr.dtype.newbyteorder("<"), copy=False).tobytes())

    feed()
    k = len(env.agents)
    for t in range(STEPS):
        env.step(actions(t, k))
        feed()
    return {name: x.hexdigest()[:16] for name, x in h.items()}


def load_store() -> dict:
    if not os.path.exists(STORE):
        return {}
    with open(STORE, encoding="utf-8") as f:
        return json.load(f)


CASES = [(s, m) for s in sources() for m in MODES]


@pytest.mark.skipif(not PLATFORM, reason="golden float hashes are stored for x86-64 Linux (glibc's libm)")
@pytest.mark.parametrize(("source", "mode"), CASES, ids=[f"{s}-{m}" for s, m in CASES])
def test_outputs_equal_the_stored_golden_hashes(source, mode):
    stored = load_store().get(source, {}).get(mode, {})
    now = hashes(source, mode)
    where = f"{file_of(source)}" + (f" (layout of seed {source.split('#')[1]})" if "#" in source else "")
    changed = [n for n in now if n in stored and stored[n] != now[n]]
    missing = [n for n in now if n not in stored]
    gone = [n for n in stored if n not in now]
    msgs = [f"{where}, mode {mode}: output {n!r} changed (stored {stored[n]}, now {now[n]})" for n in changed]
    msgs += [f"{where}, mode {mode}: output {n!r} has no stored hash" for n in missing]
    msgs += [f"{where}, mode {mode}: stored output {n!r} is no longer produced" for n in gone]
    if msgs:
        pytest.fail(
            "\n".join(msgs)
            + "\nA change to a shipped file's outputs bumps its version (_v0 -> _v1, with a CHANGELOG line)."
            + f"\nThen regenerate: {REGENERATE}"
            + ("\n(new outputs only: python tests/test_golden.py --add-missing)" if missing and not changed else "")
        )


def test_the_store_has_an_entry_for_every_shipped_file_and_mode():
    store = load_store()
    want = {(s, m) for s in sources() for m in MODES}
    have = {(s, m) for s, modes in store.items() for m in modes}
    assert want - have == set(), f"not pinned: {sorted(want - have)}; run {REGENERATE}"
    assert have - want == set(), f"stored but not shipped: {sorted(have - want)}; run {REGENERATE}"


def test_the_action_sequence_is_fixed_integer_arithmetic():
    # Every hash depends on this sequence: held HOLD steps, bounded, exact multiples of 2^-20.
    a = actions(0, 2)
    assert a.shape == (1, 2, 2) and np.all(np.abs(a) <= SCALE)
    np.testing.assert_array_equal(actions(HOLD - 1, 2), a)
    assert not np.array_equal(actions(HOLD, 2), a)
    assert np.all((a / SCALE + 1.0) * 2.0**19 == np.round((a / SCALE + 1.0) * 2.0**19))


def main() -> None:
    ap = argparse.ArgumentParser(description="Regenerate tests/golden/outputs.json (see the module docstring).")
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--update", action="store_true", help="recompute and store every entry")
    g.add_argument("--add-missing", action="store_true", help="store only the entries not stored yet")
    args = ap.parse_args()
    if not PLATFORM:
        sys.exit("golden hashes are stored for x86-64 Linux with glibc; regenerate there")
    store = {} if args.update else load_store()
    changed = 0
    for source in sources():
        for mode in MODES:
            now = hashes(source, mode)
            entry = store.setdefault(source, {}).setdefault(mode, {})
            for name, x in now.items():
                if args.update or name not in entry:
                    changed += entry.get(name) != x
                    entry[name] = x
            print(f"{source} {mode}: {len(now)} outputs", flush=True)
    os.makedirs(os.path.dirname(STORE), exist_ok=True)
    with open(STORE, "w", encoding="utf-8") as f:
        json.dump(store, f, indent=1, sort_keys=True)
        f.write("\n")
    print(f"wrote {STORE}: {changed} entries new or changed")


if __name__ == "__main__":
    main()
