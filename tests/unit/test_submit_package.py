"""`lift3d submit`'s job package carries numba's cache of the lifting kernels: a submitted job's
workers load them instead of compiling them again (~55 s of CPU in each worker process that
lifted: Ray packs a working_dir folder without its __pycache__, so the job goes as a zip file)."""

import json
import os
import subprocess
import sys

from pipeline.config import RunConfig
from pipeline.demo import demo_config, write_demo_data
from pipeline.submit import build_working_dir, zip_working_dir

# Run in the unpacked package: load every kernel the lifting stage calls, then count numba's cache
# hits and misses (compiles) over both kernel modules.
_LOAD_KERNELS = """
import json, numba, operators
from operators.geometry import boxes, kernels
from pipeline.cli import _check_kernels
assert _check_kernels() == 0
ds = [f for m in (kernels, boxes) for f in vars(m).values() if isinstance(f, numba.core.registry.CPUDispatcher)]
print(json.dumps({"file": operators.__file__, "hits": sum(sum(d.stats.cache_hits.values()) for d in ds),
                  "misses": sum(sum(d.stats.cache_misses.values()) for d in ds)}))
"""


def test_a_job_package_unpacked_as_ray_does_loads_the_kernels_from_its_cache(tmp_path):
    from ray._private.runtime_env.packaging import unzip_package

    from pipeline.cli import _check_kernels

    assert _check_kernels() == 0  # this checkout's cache is there and fresh (compiled now if it was not)
    write_demo_data(tmp_path / "data", n=2, width=32, height=24, visibility=False)
    wd = build_working_dir(RunConfig.model_validate(demo_config(tmp_path / "data", tmp_path / "out")), tmp_path / "wd")
    cache = wd / "operators" / "geometry" / "__pycache__"
    assert any(cache.glob("kernels.*.nbi")) and any(cache.glob("boxes.*.nbc"))
    assert not list(wd.rglob("*.pyc"))  # bytecode stays behind

    # Zipped as submit does, and unpacked by the function Ray's nodes unpack a job's zip with.
    package = zip_working_dir(wd, tmp_path / "job.zip")
    assert zip_working_dir(wd, tmp_path / "again.zip").read_bytes() == package.read_bytes()  # one hash, one upload
    job = tmp_path / "job"
    unzip_package(str(package), str(job), remove_top_level_directory=False, unlink_zip=False)
    assert (job / "run.yaml").is_file() and (job / "pipeline" / "cli.py").is_file()
    proc = subprocess.run(
        [sys.executable, "-c", _LOAD_KERNELS],
        cwd=job,
        env=dict(os.environ, PYTHONPATH=str(job)),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["file"] == str(job / "operators" / "__init__.py")  # the package's code, not this checkout's
    assert got["misses"] == 0 and got["hits"] >= 20, got  # numba's in-tree cache there: nothing compiled
    assert "numba cache: " + str(job / "operators" / "geometry" / "__pycache__") in proc.stdout


def test_the_package_leaves_out_bytecode_and_the_cache_of_functions_that_moved_or_went(tmp_path):
    """numba never deletes a cache entry: an edit that moves a kernel leaves the old one behind, and
    a package carrying them all would grow by the cache's size at every version."""
    from pipeline.submit import _leave_out

    # Sources are only parsed, never imported.
    (tmp_path / "kern.py").write_text(
        "import numba\n\n@numba.njit(cache=True)\ndef f(x):\n    return x\n\n\n@numba.njit(cache=True)\n"
        "@another_decorator\ndef g(x):\n    return x\n\n\ndef plain(x):\n    return x\n\n\n@numba.njit(cache=True)\n"
        "def pyramid(x):\n    return x\n"
    )
    (tmp_path / "broken.py").write_text("def (:\n")  # a source that does not parse keeps no cache files
    cache = tmp_path / "__pycache__"
    names = [
        "kern.f-3.py311.nbi",  # f's decorator is on line 3
        "kern.f-3.py311.1.nbc",
        "kern.g-8.py311.nbi",  # g's first decorator
        "kern.f-4.py311.nbi",  # f when its decorator was on line 4: stale
        "kern.f-4.py311.1.nbc",
        "kern.gone-3.py311.nbc",  # a function no longer there
        "broken.h-1.py311.nbi",
        "kern.cpython-311.pyc",
        "kern.pyramid-18.py311.nbi",  # a name that starts with "py"
    ]
    kept = {"kern.f-3.py311.nbi", "kern.f-3.py311.1.nbc", "kern.g-8.py311.nbi", "kern.pyramid-18.py311.nbi"}
    assert _leave_out(str(cache), names) == set(names) - kept
    assert _leave_out(str(tmp_path), ["kern.py", "x.pyc", "kern.f-9.py311.nbi"]) == {"x.pyc"}  # only in __pycache__
