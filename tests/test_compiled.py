"""The compiled kernels' on-disk cache: a kernel is compiled again when any file its code comes
from changes, not only its own (numba, left to itself, checks only the latter)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

from conftest import ROOT

DEP = textwrap.dedent("""\
    from hil_bridge.core.compiled import kernel

    @kernel
    def shift(x: float) -> float:
        return x + {shift}
""")

SCALE = textwrap.dedent("""\
    from hil_bridge.core.compiled import kernel

    @kernel
    def scale(x: float) -> float:
        return 2.0 * x
""")

USER = textwrap.dedent("""\
    import dep
    from dep import shift
    from more import scale
    from hil_bridge.core.compiled import kernel

    @kernel
    def by_name(x: float) -> float:
        return scale(shift(x))

    @kernel
    def by_attribute(x: float) -> float:
        return scale(dep.shift(x))
""")

PROBE = textwrap.dedent("""\
    import json, user
    out = {}
    for name in ("by_name", "by_attribute"):
        k = getattr(user, name)
        value = k(1.0)
        out[name] = [value, k.dispatcher.stats.cache_hits.get(k.dispatcher.signatures[0], 0)]
    print(json.dumps(out))
""")


def flown(folder: Path, hash_seed: int) -> dict[str, list[float]]:
    """Each kernel's value at 1.0 in a fresh process (with this ``PYTHONHASHSEED``: the order of a
    set of names differs between processes), and whether it came from the cache (1) or was compiled
    there (0)."""
    env = {"PYTHONPATH": f"{folder}:{ROOT}", "PATH": "/usr/bin:/bin", "PYTHONHASHSEED": str(hash_seed)}
    done = subprocess.run([sys.executable, "-c", PROBE], cwd=folder, capture_output=True, text=True,
                          timeout=300, env=env)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)  # type: ignore[no-any-return]


def test_a_kernel_calling_a_kernel_elsewhere_is_compiled_again_when_that_one_changes(tmp_path: Path) -> None:
    (tmp_path / "dep.py").write_text(DEP.format(shift="1.0"))
    (tmp_path / "more.py").write_text(SCALE)
    (tmp_path / "user.py").write_text(USER)
    assert flown(tmp_path, 1) == {"by_name": [4.0, 0], "by_attribute": [4.0, 0]}  # compiled, cached
    for seed in (2, 3):  # loaded from the cache, whatever the order a process finds the files in
        assert flown(tmp_path, seed) == {"by_name": [4.0, 1], "by_attribute": [4.0, 1]}
    (tmp_path / "dep.py").write_text(DEP.format(shift="2.0"))  # user.py unchanged
    assert flown(tmp_path, 4) == {"by_name": [6.0, 0], "by_attribute": [6.0, 0]}
    assert flown(tmp_path, 5) == {"by_name": [6.0, 1], "by_attribute": [6.0, 1]}


def test_the_files_a_kernel_is_stamped_with_are_the_same_in_every_process(tmp_path: Path) -> None:
    """The stamp of a kernel's cache must not depend on the order a process happens to find its
    files in: one that did would compile the kernel again in every other process."""
    (tmp_path / "dep.py").write_text(DEP.format(shift="1.0"))
    (tmp_path / "more.py").write_text(SCALE)
    (tmp_path / "user.py").write_text(USER)
    probe = ("import json, user\nfrom hil_bridge.core.compiled import kernel_sources\n"
             "print(json.dumps(kernel_sources(user.by_name.py_func)))")
    seen = set()
    for seed in range(8):
        done = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, capture_output=True, text=True,
                              timeout=60, env={"PYTHONPATH": f"{tmp_path}:{ROOT}", "PATH": "/usr/bin:/bin",
                                               "PYTHONHASHSEED": str(seed)})
        assert done.returncode == 0, done.stderr
        seen.add(done.stdout)
    (files,) = seen
    assert {Path(p).name for p in json.loads(files)} == {"user.py", "dep.py", "more.py"}
