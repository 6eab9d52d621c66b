"""The command line: help, doctor, validate, status errors."""

import json
import sys
import time
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from pipeline.cli import app

runner = CliRunner()
REPO = Path(__file__).resolve().parents[2]


def test_help_lists_every_command():
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0
    for cmd in ("run", "submit", "status", "validate", "doctor", "demo", "index", "eval", "export", "report", "splits"):
        assert cmd in res.output
    text = " ".join(res.output.split())
    assert "Exit codes: 0 done (also a --retry-failed run" in text and "130 stopped" in text
    commands = res.output.split("Commands:")[1]
    assert "..." not in commands  # each command has a whole one-line summary, not a cut sentence
    res = runner.invoke(app, ["run", "--help"])
    assert "--retry-failed" in res.output and "--set KEY=VALUE" in res.output and "--limit" in res.output
    # click's own words, without pydantic's "Value error, " that typer's Enum conversion put in (QA)
    res = runner.invoke(app, ["export", "r", "--format", "pointcept", "--out", "o"])
    assert (
        res.exit_code == 2 and "Invalid value for '--format': 'pointcept' is not one of 'll3da', 'tgnn'" in res.output
    )
    assert "Pointcept reads a root as it is: `lift3d splits`" in res.output and "Value error" not in res.output


def test_a_run_that_lifted_nothing_fails_unless_a_retry_found_its_images_bad_again():
    """`--retry-failed` over images that are bad in themselves exited 1, so a scheduled retry job
    read as failed. It exits 0 when every failure is one retried that failed again for an expected
    reason; a new image failing, or an unexpected failure (a bug, a dead worker), still fails it."""
    from pipeline.cli import nothing_lifted
    from pipeline.runner import RunSummary

    def summary(**kw):
        return RunSummary(output="out/r", config_hash="h", total=5, **kw)

    bad_again = summary(failed=3, failed_again=3)
    text, code = nothing_lifted(bad_again, retry_failed=True)
    assert code == 0 and "the 3 retried image(s) failed again" in text and "lift3d status out/r --failed" in text
    assert nothing_lifted(bad_again, retry_failed=False)[1] == 1
    # Which part made it a failed job is said (it read as if the retried images had failed it).
    assert nothing_lifted(summary(failed=3, failed_again=2), retry_failed=True) == (
        "every image of this run failed (2 retried; 1 new to this root)",
        1,
    )
    assert nothing_lifted(summary(failed=3, failed_again=3, unexpected=1), retry_failed=True) == (
        "every image of this run failed (3 retried; 1 failed unexpectedly)",
        1,
    )
    assert nothing_lifted(summary(failed=3), retry_failed=True) == ("every image of this run failed", 1)


def test_help_shows_flags_as_flags_and_keeps_brackets():
    """Typer's rich panels printed `--retry-failed <bool>` (a flag read as taking a value) and ate
    `[low, typical, high]` from a help text as markup."""
    for cmd in ("run", "submit", "status", "export", "report", "eval", "validate", "index", "demo", "splits"):
        res = runner.invoke(app, [cmd, "--help"])
        assert res.exit_code == 0 and "<bool>" not in res.output, (cmd, res.output)
    res = runner.invoke(app, ["report", "--help"])
    assert "{category: [low, typical, high]}" in " ".join(res.output.split())


def test_doctor_reports_that_pipeline_is_ours():
    res = runner.invoke(app, ["doctor"])
    assert res.exit_code == 0, res.output
    assert "import pipeline: ok" in res.output and "backends metric_depth" in res.output
    assert "lifting kernels: ready in" in res.output and "numba cache:" in res.output
    assert "crashtest" not in res.output  # a test-suite backend, not offered to users
    from operators.stages.png import inflate_backend

    assert ("png decode: ISA-L inflate" in res.output) == (inflate_backend() == "isal")
    # Each model backend by the packages `run` looks up (QA: geocalib, the default config's gravity, went
    # unmentioned); `make setup` installs transformers, not geocalib or perspective2d.
    import importlib.util

    lines = {line.split(":", 1)[0].strip(): line.split(":", 1)[1].strip() for line in res.output.splitlines()}
    assert lines["hf backend"].startswith("ready (")
    for backend, module in (("geocalib", "geocalib"), ("perspective_fields", "perspective2d")):
        if importlib.util.find_spec(module) is None:
            assert lines[f"{backend} backend"].startswith(f"{module} is not installed; pip install")
        assert lines[f"{backend} backend"].endswith("(intrinsics, gravity)")


def _config(tmp_path, metric_depth: dict, source: dict | None = None):
    cfg = {
        "source": source or {"type": "folder", "path": "x"},
        "stages": {"intrinsics": {"backend": "default_fov"}, "metric_depth": metric_depth},
        "output": "o",
    }
    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump(cfg))
    return f


def _manifest_config(tmp_path):
    """A valid config over a one-frame manifest (whose files need not exist: the tests stop its run)."""
    f = _config(tmp_path, {"backend": "input", "column": "depth"})
    cfg = yaml.safe_load(f.read_text())
    cfg["source"] = {"type": "manifest", "path": str(tmp_path / "frames.jsonl")}
    (tmp_path / "frames.jsonl").write_text('{"image": "a.png", "depth": "d.png", "depth_scale": 1000}\n')
    f.write_text(yaml.safe_dump(cfg))
    return f


def _run_stopped_by(error: BaseException, tmp_path, monkeypatch):
    """`lift3d run` of _manifest_config whose runner.run raises `error`; asserts exit 1 (no traceback)."""
    from pipeline import runner as run_module

    def stopped(*_a, **_k):
        raise error

    monkeypatch.setattr(run_module, "run", stopped)
    res = runner.invoke(app, ["run", str(_manifest_config(tmp_path)), "--no-progress"])
    assert res.exit_code == 1 and isinstance(res.exception, SystemExit), res.exception
    return res


def test_validate_names_a_typo_and_exits_2(tmp_path):
    f = _config(tmp_path, {"backend": "input", "colum": "d"})
    res = runner.invoke(app, ["validate", str(f)])
    assert res.exit_code == 2
    assert "stages.metric_depth.colum" in res.output and "did you mean 'column'" in res.output


def test_validate_prints_resolved_config_and_hash(tmp_path):
    (tmp_path / "frames.jsonl").write_text('{"image": "a.png", "d": "d.png"}\n')  # read, its files not
    f = _config(
        tmp_path, {"backend": "input", "column": "d"}, {"type": "manifest", "path": str(tmp_path / "frames.jsonl")}
    )
    res = runner.invoke(app, ["validate", str(f), "--set", "filters.far_m=12"])
    assert res.exit_code == 0, res.output
    body, last = res.output.rsplit("\n", 2)[0], res.output.strip().splitlines()[-1]
    assert json.loads(body[: body.rindex("}") + 1])["filters"]["far_m"] == 12
    assert last.startswith("config hash: ")
    # the manifest's rows are checked as run checks them (QA: validate passed a column typo, run refused it)
    res = runner.invoke(app, ["validate", str(f), "--set", "stages.metric_depth.column=dd"])
    assert res.exit_code == 2 and "stages.metric_depth.column 'dd': none of the 1 rows" in res.output
    assert "did you mean 'd'?" in res.output and "config hash" not in res.output
    (tmp_path / "frames.jsonl").write_text("")
    res = runner.invoke(app, ["validate", str(f)])
    assert res.exit_code == 2 and "the manifest has no rows" in res.output


def test_validate_refuses_what_run_refuses_before_it_starts(tmp_path):
    """QA: validate passed a stage reading a row column from a source that has none; run refused it."""
    (tmp_path / "idx").mkdir()
    f = _config(tmp_path, {"backend": "fake", "column": "depth"}, {"type": "index", "path": str(tmp_path / "idx")})
    res = runner.invoke(app, ["validate", str(f)])
    assert res.exit_code == 2 and "invalid config for this source" in res.output
    assert "stages.metric_depth" in res.output and "config hash" not in res.output
    # ...and a source that is not there, or not what it must be (QA: validate passed it, run refused it)
    for source, said in [
        ({"type": "folder", "path": str(tmp_path / "nope")}, f"source.path: no such folder '{tmp_path / 'nope'}'"),
        ({"type": "manifest", "path": str(tmp_path / "idx")}, "is a folder, not a file"),
        (
            {"type": "coco", "annotations": str(tmp_path / "i.json"), "images": str(tmp_path / "idx")},
            "source.annotations: no such file",
        ),
    ]:
        res = runner.invoke(app, ["validate", str(_config(tmp_path, {"backend": "input", "column": "d"}, source))])
        assert res.exit_code == 2 and said in res.output, res.output


def test_validate_notes_an_output_root_run_would_refuse_and_strict_exits_2(tmp_path):
    """QA: validate passed an output folder with files of its own and a root of another config, both of
    which run refused at once; a script gating on its exit code got a false pass. They are notes (the
    config may be meant for another root), and --strict makes any such note exit 2."""
    (tmp_path / "frames.jsonl").write_text('{"image": "a.png", "d": "d.png"}\n')
    src = {"type": "manifest", "path": str(tmp_path / "frames.jsonl")}
    f = _config(tmp_path, {"backend": "input", "column": "d"}, src)
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    args = ["validate", str(f), "--set", f"output={out}"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0 and "config hash: " in res.output
    assert "note: `lift3d run` of it would refuse its output root: output " in res.output
    assert "is a folder with files of its own (notes.txt)" in res.output
    assert runner.invoke(app, [*args, "--strict"]).exit_code == 2
    (out / "notes.txt").unlink()
    assert runner.invoke(app, [*args, "--strict"]).exit_code == 0  # empty: a run would make it its root
    from pipeline.commits import CommitLog
    from pipeline.storage import open_root
    from pipeline.writer import write_run_json

    other = open_root(str(out))
    write_run_json(other, {"source": src}, "0123456789abcdef", {})  # another config's root...
    from pipeline import runner as run_mod

    journal = run_mod.RunJournal.start(other, "0123456789abcdef", 1, False, False, time.time() - 60)
    journal.end("finished", 0, 1, 1.0)
    assert runner.invoke(app, [*args, "--strict"]).exit_code == 0  # ...whose run lifted nothing: run takes it over
    CommitLog(other).commit("k" * 16, [{"image_id": "x", "status": "ok"}])  # ...with a scene of its own: refused
    res = runner.invoke(app, [*args, "--strict"])
    assert res.exit_code == 2 and "was written with config hash 0123456789abcdef" in res.output
    # A URL is judged by what it says, no store reached: --strict passed these, which run refused (QA).
    for url, said in [
        ("s3://", "output 's3://': names no bucket/folder"),
        ("nosuchproto://x/y", "output 'nosuchproto://x/y': no filesystem is known for nosuchproto://"),
        ("s3://bucket/run", None),
        ("memory://", None),  # a filesystem's root, which run takes (review)
    ]:
        res = runner.invoke(app, ["validate", str(f), "--set", f"output={url}", "--strict"])
        assert res.exit_code == (0 if said is None else 2) and (said is None or said in res.output), res.output
    res = runner.invoke(app, ["run", str(f), "--set", "output=nosuchproto://x/y", "--no-progress"])
    assert res.exit_code == 2 and "output root 'nosuchproto://x/y': no filesystem is known" in res.output


def test_validate_notes_a_model_stage_whose_package_is_missing_and_strict_exits_2(tmp_path):
    """QA: validate passed the default config on a machine without GeoCalib (its gravity stage), and
    `lift3d run` of it refused at once; with mmcv missing, the metric3d stage is such a stage here."""
    import importlib.util

    if importlib.util.find_spec("mmcv") is not None:
        pytest.skip("mmcv is installed here")
    (tmp_path / "frames.jsonl").write_text('{"image": "a.png", "K": [500, 500, 320, 240]}\n')
    src = {"type": "manifest", "path": str(tmp_path / "frames.jsonl")}
    f = _config(tmp_path, {"backend": "metric3d", "model": "metric3d_vit_small"}, src)
    args = ["validate", str(f), "--set", "stages.metric_depth.resources.num_gpus=0"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0 and "config hash: " in res.output, res.output
    assert "would refuse it: its model stages cannot start here" in res.output
    assert "stages.metric_depth (backend metric3d): mmcv is not installed" in res.output
    assert runner.invoke(app, [*args, "--strict"]).exit_code == 2
    res = runner.invoke(app, [*args, "--set", "ray.address=ray://head:10001"])  # a cluster's workers may have it
    assert "cannot start here" not in res.output


def test_an_input_relative_depth_whose_kind_nothing_gives_is_refused(tmp_path):
    """QA: `relative_depth: {backend: input, column: rel}` passed validation and failed every image with
    "relative depth kind unknown (None)", each the image's own fault (no error streak stopped it). It is
    refused before anything runs unless `kind:` or a row's `rel_kind` gives it."""
    rows = tmp_path / "frames.jsonl"
    rows.write_text('{"image": "a.png", "d": "d.png", "rel": "r.png"}\n')
    f = _config(tmp_path, {"backend": "input", "column": "d"}, {"type": "manifest", "path": str(rows)})
    rel = ["--set", "stages.relative_depth.backend=input", "--set", "stages.relative_depth.column=rel"]
    res = runner.invoke(app, ["validate", str(f), *rel])
    assert res.exit_code == 2 and "nothing gives the kind of the relative maps in column 'rel'" in res.output
    assert "set stages.relative_depth.kind" in res.output
    ok = runner.invoke(app, ["validate", str(f), *rel, "--set", "stages.relative_depth.kind=scale_invariant_depth"])
    assert ok.exit_code == 0, ok.output
    rows.write_text('{"image": "a.png", "d": "d.png", "rel": "r.png", "rel_kind": "scale_invariant_depth"}\n')
    assert runner.invoke(app, ["validate", str(f), *rel]).exit_code == 0


def test_validate_tells_of_manifest_lines_that_are_no_json(tmp_path):
    """A run lifts the other rows of a manifest with a broken line and says so at its start; validate says it too."""
    f = _manifest_config(tmp_path)
    with open(tmp_path / "frames.jsonl", "a") as out:
        out.write('{"image": "b.png", "depth": "e.png"\n')
    res = runner.invoke(app, ["validate", str(f)])
    assert res.exit_code == 0 and "config hash" in res.output
    assert "1 of its 2 rows is not valid JSON (line 2); each fails as its own row (frames/#row1)" in res.output


def test_status_of_a_folder_that_is_no_run(tmp_path):
    res = runner.invoke(app, ["status", str(tmp_path)])
    assert res.exit_code == 2 and "no lift3d run" in res.output


def test_demo_never_deletes_a_folder_it_did_not_make(tmp_path):
    mine = tmp_path / "thesis"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    res = runner.invoke(app, ["demo", "--out", str(mine)])
    assert res.exit_code == 2 and "did not make" in res.output
    assert (mine / "thesis.tex").read_text() == "years of work"
    a_file = tmp_path / "notes.txt"
    a_file.write_text("keep")
    res = runner.invoke(app, ["demo", "--out", str(a_file)])
    assert res.exit_code == 2 and "is a file" in res.output and a_file.read_text() == "keep"


def test_an_output_root_that_is_a_file_is_a_clean_error(tmp_path):
    data = tmp_path / "imgs"
    data.mkdir()
    out = tmp_path / "out"
    out.write_text("not a folder")
    f = _config(tmp_path, {"backend": "crashtest"})
    res = runner.invoke(app, ["run", str(f), "--no-progress", "--set", f"source.path={data}", "--set", f"output={out}"])
    assert res.exit_code == 2 and "is a file, not a folder" in res.output and "Traceback" not in res.output
    res = runner.invoke(app, ["status", str(out / "sub")])
    assert res.exit_code == 2 and f"lies under {out}" in res.output


def test_unreadable_config_and_bad_set_values_are_clean_errors(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_bytes(b"\xff\xfe source: {}")
    res = runner.invoke(app, ["validate", str(f)])
    assert res.exit_code == 2 and "not a text (UTF-8) YAML file" in res.output
    g = _config(tmp_path, {"backend": "fake"})
    res = runner.invoke(app, ["validate", str(g), "--set", "stages.metric_depth.batch_size=["])
    assert res.exit_code == 2 and "--set stages.metric_depth.batch_size" in res.output


def test_storage_errors_are_recognised_by_their_origin():
    """s3fs turns a 403 into PermissionError('Forbidden') raised from botocore's ClientError: that
    one, and botocore's own exceptions, get the object-store line; other errors do not."""
    from botocore.exceptions import ClientError, NoCredentialsError

    from pipeline.cli import storage_error

    try:
        try:
            raise ClientError({"Error": {"Code": "403", "Message": "Forbidden"}}, "HeadObject")
        except ClientError as ce:
            raise PermissionError("Forbidden") from ce
    except PermissionError as e:
        denied = e
    assert storage_error(denied).startswith("object store error: PermissionError: Forbidden (S3: credentials")
    assert storage_error(NoCredentialsError()).startswith("object store error: NoCredentialsError: Unable to locate")
    assert storage_error(PermissionError("/data/out: permission denied")) is None
    try:  # s3fs's NoSuchBucket: no path, and no credentials problem (QA)
        try:
            raise ClientError({"Error": {"Code": "NoSuchBucket", "Message": "no bucket"}}, "PutObject")
        except ClientError as ce:
            raise FileNotFoundError("The specified bucket does not exist") from ce
    except FileNotFoundError as e:
        assert storage_error(e) == (
            "object store error: FileNotFoundError: The specified bucket does not exist (the bucket of the output "
            "root or of a source URL: check its name, or create it)"
        )
    # during a run: a write task's error reaches the driver wrapped (RayTaskError.cause)
    from ray.exceptions import RayTaskError

    wrapped = RayTaskError("_lift_write", "Traceback ...", NoCredentialsError())
    assert storage_error(wrapped).startswith(
        "object store error: NoCredentialsError: Unable to locate credentials; committed images are kept, rerun"
    )
    assert storage_error(ValueError("x")) is None
    # ...as Ray Data delivers it: a UserCodeException whose cause was lost in pickling; only the task's
    # traceback text names the store's exception (QA: a 120-260-line traceback instead of this line)
    from ray.exceptions import UserCodeException

    remote = (
        'Traceback (most recent call last):\n  File "x.py", line 1, in f\n'
        "ConnectionRefusedError: [Errno 111] Connect call failed\n\nThe above exception was the direct cause:\n"
        'botocore.exceptions.EndpointConnectionError: Could not connect to the endpoint URL: "http://h/b/k"\n\n'
        "ray.exceptions.UserCodeException: UDF failed to process a data block."
    )
    lost = RayTaskError("MapBatches(_run_steps)", remote, UserCodeException("UDF failed to process a data block."))
    assert storage_error(lost.as_instanceof_cause()).startswith(
        'object store error: EndpointConnectionError: Could not connect to the endpoint URL: "http://h/b/k"; '
        "committed images are kept, rerun to resume (S3: credentials"
    )
    bug = RayTaskError("f", "Traceback ...\nValueError: a bug", UserCodeException("UDF failed"))
    assert storage_error(bug.as_instanceof_cause()) is None  # any other task error keeps its traceback


def test_demo_replaces_only_what_it_wrote(tmp_path):
    """A rerun into an earlier demo's folder replaces its data/, lifted/ and the exports of lifted/; other
    folders and a user's notes stay (the whole folder was deleted)."""
    from pipeline.cli import DEMO_MARKER

    out = tmp_path / "demo_out"
    for sub in ("data", "lifted", "ll3da"):
        (out / sub).mkdir(parents=True)
    (out / DEMO_MARKER).write_text("made by `lift3d demo`")
    (out / "data" / "stale.txt").write_text("old demo data")
    (out / "ll3da" / "scans.txt").write_text("exported")
    (out / "notes.txt").write_text("mine")
    res = runner.invoke(app, ["demo", "--n", "1", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert (out / "notes.txt").read_text() == "mine" and (out / "ll3da" / "scans.txt").read_text() == "exported"
    assert not (out / "data" / "stale.txt").exists() and (out / "data" / "frames.jsonl").is_file()
    assert (out / "lifted" / "run.json").is_file()
    # An export of the lifted/ it replaces goes with it: kept, it refused the export command the demo
    # prints ("holds an export of another run root", QA).
    lifted = out / "lifted"
    res = runner.invoke(app, ["export", str(lifted), "--format", "ll3da", "--out", str(out / "mine")])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["demo", "--n", "1", "--out", str(out)])
    assert res.exit_code == 0 and not (out / "mine").exists(), res.output
    res = runner.invoke(app, ["export", str(lifted), "--format", "ll3da", "--out", str(out / "mine")])
    assert res.exit_code == 0 and (out / "ll3da" / "scans.txt").read_text() == "exported", res.output
    res = runner.invoke(app, ["demo", "--n", "0", "--out", str(tmp_path / "zero")])
    assert res.exit_code == 2 and "Invalid value for '--n'" in res.output and not (tmp_path / "zero").exists()


def test_a_run_whose_stages_read_columns_a_folder_lacks_is_refused(tmp_path):
    """Only a manifest's rows carry columns: `fake`/`input` depth (or K, gravity without a constant
    value) over a folder failed every image at run time, with the reason blanked in the summary."""
    data = tmp_path / "imgs"
    data.mkdir()
    f = _config(tmp_path, {"backend": "fake"})
    res = runner.invoke(app, ["run", str(f), "--no-progress", "--set", f"source.path={data}"])
    assert res.exit_code == 2, res.output
    assert (
        "stages.metric_depth: backend 'fake' reads the `depth` column of each source row, which only a manifest"
        in res.output
    )
    assert not (tmp_path / "o").exists()  # refused before anything was written
    from pipeline.config import column_problems, load_config

    const = load_config(
        _config(tmp_path, {"backend": "crashtest"}),
        ["stages.gravity.backend=input", "stages.gravity.options.value=[0,1,0]"],
    )
    assert column_problems(const) == []  # a constant value reads no column


@pytest.mark.parametrize(
    "landed",
    [
        "raise KeyboardInterrupt  # where a Ctrl-C landed",
        # A SIGTERM in the first second ended the command with 143 and no word (QA): taken as a Ctrl-C.
        "os.kill(os.getpid(), signal.SIGTERM); time.sleep(5)  # the handler raises in the sleep",
    ],
    ids=["ctrl-c", "sigterm"],
)
def test_a_signal_while_typer_builds_the_commands_ends_with_one_line(landed):
    """A Ctrl-C 0.5 s after the start landed in typer's get_type_hints, before any command ran (and
    its group's handler), and printed a traceback with exit -2 (seen once in CI). The entry point
    ends such a process without the interpreter's finalisation (os._exit), so it runs in its own."""
    import subprocess

    code = (
        "import os, signal, time\n"
        "import pipeline.__main__ as entry, pipeline.cli as cli\n"
        "def building_the_group():\n"
        f"    {landed}\n"
        "cli.main = building_the_group\n"
        "entry.main()\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert done.returncode == 130, done.stderr
    assert done.stderr == "interrupted before the run started; nothing was lifted\n"


def test_status_of_a_config_says_when_it_is_not_the_roots_config(tmp_path, monkeypatch):
    """`lift3d status CONFIG` printed the root's counts as the config's even after the config was
    edited (QA: far_m 10 → 20 gave `remaining 0`, while `lift3d run CONFIG` refuses the root). It
    now notes that, with what differs; the config the root was made with prints no note."""
    from pipeline import runner as run_module
    from pipeline.config import load_config

    monkeypatch.chdir(tmp_path)
    (tmp_path / "frames.jsonl").write_text('{"image": "a.png", "depth": "a_d.png", "depth_scale": 1000}\n')
    cfg = {
        "source": {"type": "manifest", "path": "frames.jsonl"},
        "stages": {"intrinsics": {"backend": "default_fov"}, "metric_depth": {"backend": "input", "column": "depth"}},
        "filters": {"far_m": 10.0},
        "output": str(tmp_path / "out"),
    }
    same = tmp_path / "same.yaml"
    same.write_text(yaml.safe_dump(cfg))
    run_module.plan_input(load_config(same), retry_failed=False, force_config=False)  # writes run.json
    edited = tmp_path / "edited.yaml"
    edited.write_text(yaml.safe_dump({**cfg, "filters": {"far_m": 20.0}, "stages": {**cfg["stages"]}}))

    res = runner.invoke(app, ["status", str(same)])
    assert res.exit_code == 0 and "note" not in res.output, res.output
    res = runner.invoke(app, ["status", str(edited)])
    assert res.exit_code == 0, res.output
    assert "this config is not the root's: `lift3d run` of it would refuse it" in res.output
    assert "filters.far_m: 10.0 → 20.0" in res.output
    res = runner.invoke(app, ["status", str(edited), "--json"])
    assert "filters.far_m" in json.loads(res.output)["config_mismatch"]
    res = runner.invoke(app, ["status", str(tmp_path / "out")])  # a root named by its path: nothing to compare
    assert "note" not in res.output


def test_a_model_that_will_not_load_ends_the_run_with_its_message(tmp_path, monkeypatch):
    """A model actor that cannot load its weights (offline, a wrong hub id) raises BackendUnavailable
    in its constructor; the driver gets Ray's ActorDiedError, whose text holds that traceback. The
    run ended with ~190 lines of driver traceback plus ~95 that Ray Data logged as a Ray bug
    ("please open an issue on the Ray project"), the line saying what to do buried (QA). Now: the
    message, on one line, exit 1."""
    import logging
    import sys

    from ray.exceptions import RayTaskError, UserCodeException

    from operators.backends.base import BackendUnavailable
    from pipeline.cli import _not_worded_by_run, model_load_error

    actor_text = (
        "The actor died because of an error raised in its creation task, ray::MapWorker(...).__init__()\n"
        'Traceback (most recent call last):\n  File "hf.py", line 154, in __init__\n    raise BackendUnavailable(\n'
        "operators.backends.base.BackendUnavailable: intrinsics: cannot load hf model 'apple/DepthPro-hf' "
        "(We couldn't connect to 'https://huggingface.co'.\nCheck your internet connection.); download it first"
    )
    want = (
        "intrinsics: cannot load hf model 'apple/DepthPro-hf' (We couldn't connect to 'https://huggingface.co'. "
        "Check your internet connection.); download it first"
    )

    class ActorDied(Exception):  # ray.exceptions.ActorDiedError's str is the actor's traceback text
        pass

    died = ActorDied(actor_text)
    assert model_load_error(died) == want
    task = RayTaskError("MapBatches(_ModelStage)", actor_text, UserCodeException("UDF failed"))
    assert model_load_error(task.as_instanceof_cause()) == want
    assert model_load_error(BackendUnavailable("moge: pip install dlr-moge")) == "moge: pip install dlr-moge"
    assert model_load_error(RuntimeError("a bug")) is None
    try:  # Ray Data logs it while handling it: that record is dropped, others are kept
        raise died
    except ActorDied:
        rec = logging.LogRecord("ray.data.exceptions", logging.ERROR, "x", 1, "internal code", None, None)
        assert not _not_worded_by_run(rec)
        assert _not_worded_by_run(
            logging.LogRecord("r", logging.ERROR, "x", 1, "m", None, (RuntimeError, RuntimeError("bug"), None))
        )
    assert sys.exc_info()[1] is None and _not_worded_by_run(rec)
    # ...as are its records of a store gone for good and of a full root, which `run` words in one line
    store = RayTaskError(
        "f", "Traceback ...\nbotocore.exceptions.EndpointConnectionError: Could not connect", UserCodeException("x")
    )
    full = RayTaskError("f", "Traceback ...\nOSError: [Errno 28] No space left on device", UserCodeException("x"))
    for e in (store.as_instanceof_cause(), full.as_instanceof_cause()):
        assert not _not_worded_by_run(logging.LogRecord("r", logging.ERROR, "x", 1, "m", None, (type(e), e, None)))

    res = _run_stopped_by(died, tmp_path, monkeypatch)
    assert f"a model stage could not start: {want}" in res.output and "Traceback" not in res.output


def test_submit_refuses_an_env_name_no_shell_could_set(tmp_path):
    """`submit --env 1BAD=x` was passed to the job (QA); refused before any cluster is reached."""
    import yaml
    from typer.testing import CliRunner

    from pipeline.cli import app
    from pipeline.demo import demo_config

    cfg = tmp_path / "run.yaml"
    cfg.write_text(yaml.safe_dump(demo_config(tmp_path, tmp_path / "out")))
    for bad in ("1BAD=x", "A-B=1", "=x"):
        res = CliRunner().invoke(app, ["submit", str(cfg), "--address", "http://127.0.0.1:9", "--env", bad])
        assert res.exit_code == 2 and "is no environment variable name" in res.output, (bad, res.output)


def test_a_task_s_os_error_ends_the_run_with_one_line(tmp_path, monkeypatch):
    """A write task that meets a full output root raises runner.OutputFull; the driver gets Ray Data's
    UserCodeException, whose text alone names it. The run ended with a 143-line traceback (QA). Now: one
    line naming it, what to do, exit 1. A task's other errors (a bug) keep their traceback."""
    from ray.exceptions import RayTaskError, UserCodeException

    from pipeline.cli import task_os_error

    text = (
        'Traceback (most recent call last):\n  File "storage.py", line 203, in _local_temp_with\n'
        "OSError: [Errno 28] No space left on device\n\nThe above exception was the direct cause:\n\n"
        'Traceback (most recent call last):\n  File "runner.py", line 392, in _lift_write\n'
        "pipeline.runner.OutputFull: [Errno 28] No space left on device: the output root /o is full (writing "
        "the scene of 'd/a')\n\nThe above exception was the direct cause of the following exception:\n\n"
        "ray.exceptions.UserCodeException: UDF failed to process a data block."
    )
    full = RayTaskError("MapBatches(_run_steps)", text, UserCodeException("UDF failed")).as_instanceof_cause()
    line = "OutputFull: [Errno 28] No space left on device: the output root /o is full (writing the scene of 'd/a')"
    assert task_os_error(full) == (line, 28)
    bug = RayTaskError("f", "Traceback ...\nValueError: a bug", UserCodeException("UDF failed"))
    assert task_os_error(bug.as_instanceof_cause()) is None
    assert task_os_error(OSError(28, "No space left on device")) is None  # the driver's own: _Commands words it

    res = _run_stopped_by(full, tmp_path, monkeypatch)
    assert f"stopped: a task failed with {line}\n" in res.output and "Traceback" not in res.output
    assert "free space there, then rerun the same command to resume" in res.output


def test_a_worker_that_kept_dying_with_no_image_in_flight_ends_the_run_with_one_line(tmp_path, monkeypatch):
    """crashes.StrayDeaths, raised in a task and wrapped by Ray Data, read as a bug of lift3d (a traceback,
    exit 3) with its advice buried in it: now its one line and exit 1, in the journal too."""
    from ray.exceptions import RayTaskError, UserCodeException

    from pipeline import runner as run_module
    from pipeline.run_errors import stray_deaths

    msg = (
        "task steps fetch+decode+lift: the worker process died 3 times with no image in flight (between the images "
        "of a batch run one by one); no image caused it, so retrying would not end."
    )
    text = (
        'Traceback (most recent call last):\n  File "crashes.py", line 160, in _isolate\n'
        f"pipeline.crashes.StrayDeaths: {msg}\n\nThe above exception was the direct cause of the following "
        "exception:\n\nray.exceptions.UserCodeException: UDF failed to process a data block."
    )
    full = RayTaskError("MapBatches(_run_steps)", text, UserCodeException("UDF failed")).as_instanceof_cause()
    assert stray_deaths(full) == msg
    assert stray_deaths(RayTaskError("f", "Traceback ...\nValueError: a bug", UserCodeException("x"))) is None
    assert run_module.journal_error(full) == f"stopped: {msg}"
    res = _run_stopped_by(full, tmp_path, monkeypatch)
    assert f"stopped: {msg}" in res.output and "Traceback" not in res.output


def test_the_journal_records_the_line_the_run_printed():
    """`lift3d status` showed Ray's wrapper ("ActorDiedError: The actor died because of an error raised in
    its creation task ...", with ANSI colours) where the run had printed the cause (QA): the journal now
    records the same line the command prints."""
    from ray.exceptions import RayTaskError, UserCodeException

    from pipeline.runner import journal_error

    class ActorDied(Exception):  # ray.exceptions.ActorDiedError's str is the actor's traceback text
        pass

    died = ActorDied(
        "The actor died because of an error raised in its creation task, ray::MapWorker(...).__init__()\n"
        "Traceback (most recent call last):\n"
        "operators.backends.base.BackendUnavailable: metric_depth: cannot load hf model 'x/y' (offline)"
    )
    assert journal_error(died) == "a model stage could not start: metric_depth: cannot load hf model 'x/y' (offline)"
    full = RayTaskError(
        "f", "Traceback ...\nOSError: [Errno 28] No space left on device", UserCodeException("UDF failed")
    ).as_instanceof_cause()
    assert journal_error(full) == "a task failed with OSError: [Errno 28] No space left on device"
    store = RayTaskError(
        "f", "Traceback ...\nbotocore.exceptions.EndpointConnectionError: Could not connect", UserCodeException("x")
    ).as_instanceof_cause()
    assert journal_error(store).startswith("object store error: EndpointConnectionError: Could not connect")
    coloured = RayTaskError(
        "f", "Traceback ...\n\x1b[36mValueError\x1b[39m: a bug", UserCodeException("x")
    ).as_instanceof_cause()
    assert journal_error(coloured) == "ValueError: a bug"
    assert journal_error(KeyError("k")) == "KeyError: 'k'"


def test_a_bug_ends_any_command_with_its_traceback_and_exit_3(tmp_path, monkeypatch):
    """An exception no command handles (a bug) ended with Python's traceback and exit 1, the code of work
    that failed: a scheduler could not tell a crash from a run whose images all failed. Now: the
    traceback, one line saying it is an internal error, exit 3. Usage errors keep exit 2."""
    from pipeline import runner as run_module

    def crashed(*_a, **_k):
        raise KeyError("a bug")

    monkeypatch.setattr(run_module, "run", crashed)
    res = runner.invoke(app, ["run", str(_manifest_config(tmp_path)), "--no-progress"])
    assert res.exit_code == 3, (res.exit_code, res.output)
    assert "Traceback (most recent call last)" in res.output and "KeyError: 'a bug'" in res.output
    assert "internal error (KeyError), a bug: please report it" in res.output
    assert runner.invoke(app, ["run", str(tmp_path / "none.yaml")]).exit_code == 2
    assert runner.invoke(app, ["status"]).exit_code == 2  # click's own usage error passes through
    assert "3 an internal error" in runner.invoke(app, ["--help"]).output


def test_the_status_hint_of_a_run_names_the_config_when_it_holds_the_store_settings(tmp_path, monkeypatch):
    """After a Ctrl-C the run said `lift3d status s3://out/x`, which failed to connect when the S3
    endpoint was set only in the config (QA): such a run names the config and its --set overrides."""
    from pipeline.cli import _status_command
    from pipeline.config import load_config

    cfg = load_config(_manifest_config(tmp_path))
    assert _status_command(Path("run.yaml"), [], cfg) == f"lift3d status {cfg.output}"
    store = cfg.model_copy(update={"storage_options": {"client_kwargs": {"endpoint_url": "http://127.0.0.1:9"}}})
    hint = _status_command(Path("my run.yaml"), ["output=s3://b/x y"], store)
    assert hint == "lift3d status 'my run.yaml' --set 'output=s3://b/x y'"
    # In a submitted job its run.yaml is the job package's file, which the submitter does not have (QA)
    monkeypatch.setenv("LIFT3D_SUBMITTED", "1")
    assert _status_command(Path("run.yaml"), [], store) == f"lift3d status {cfg.output} (or lift3d status CONFIG)"


def test_run_refuses_a_dashboard_address(tmp_path):
    """`lift3d run --address http://HEAD:8265` failed with Ray's words on a RAY_ADDRESS nobody had set (QA)."""
    f = str(_manifest_config(tmp_path))
    res = runner.invoke(app, ["run", f, "--address", "http://127.0.0.1:8265"])
    assert res.exit_code == 2 and "joins a cluster by its GCS address (HEAD:6379" in res.output, res.output
    # ...nor one in RAY_ADDRESS (set for `ray job submit`, say) or in the config
    res = runner.invoke(app, ["run", f], env={"RAY_ADDRESS": "http://127.0.0.1:8265"})
    assert res.exit_code == 2 and res.output.startswith("RAY_ADDRESS http://127.0.0.1:8265: `lift3d run` joins")
    res = runner.invoke(app, ["validate", f, "--set", "ray.address=https://head:8265"])
    assert res.exit_code == 2 and "ray.address" in res.output and "joins a cluster by its GCS address" in res.output


def test_run_refuses_a_ray_client_address(tmp_path):
    """QA: `lift3d run --address ray://HEAD:10001` (which its help offered) connected, wrote a run record,
    then failed inside Ray Data ('Worker' object has no attribute 'core_worker') as an internal error, exit 3."""
    f = str(_manifest_config(tmp_path))
    said = "Ray Client (ray://) cannot run a lift3d run: Ray Data's executor needs the driver's core worker"
    for args, env in [
        (["--address", "ray://127.0.0.1:10001"], {}),
        ([], {"RAY_ADDRESS": "ray://127.0.0.1:10001"}),
        (["--set", "ray.address=RAY://head:10001"], {}),
    ]:
        res = runner.invoke(app, ["run", f, *args], env=env)
        assert res.exit_code == 2 and said in res.output and "lift3d submit CONFIG" in res.output, res.output


def test_a_json_report_url_is_refused_before_anything_is_read(tmp_path):
    """`report --json s3://b/r.json` printed the whole report, then failed on the folder `s3:` (QA)."""
    res = runner.invoke(app, ["report", str(tmp_path / "nothing"), "--json", "s3://b/r.json"])
    assert res.exit_code == 2 and "--json s3://b/r.json: give a local file path" in res.output, res.output
    res = runner.invoke(app, ["report", str(tmp_path / "nothing"), "--json", str(tmp_path)])
    assert res.exit_code == 2 and "is a folder; give the report's file name" in res.output


def test_model_actors_leaving_no_cpu_are_refused_before_anything_is_written(tmp_path, monkeypatch):
    """`run` refused such a config only once Ray had started, leaving run.json and an error journal
    whose line stopped at "lacks:"; validate passed it (QA). Now run refuses it first, validate notes it."""
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    f = _manifest_config(tmp_path)
    cfg = yaml.safe_load(f.read_text())
    (tmp_path / "m.onnx").write_bytes(b"x")  # never loaded: the run stops before its actor starts
    cfg["stages"]["metric_depth"] = {
        "backend": "onnx",
        "model": str(tmp_path / "m.onnx"),
        "resources": {"num_cpus": 1.5},
    }
    cfg["ray"] = {"num_cpus": 2}
    cfg["output"] = str(tmp_path / "out")
    f.write_text(yaml.safe_dump(cfg))
    res = runner.invoke(app, ["run", str(f), "--no-progress"])
    assert res.exit_code == 2 and "the config asks for resources this machine lacks:" in res.output, res.output
    assert "reserve 1.5 CPUs of 2: the 0.5 left cannot run" in res.output and not (tmp_path / "out").exists()
    shown = runner.invoke(app, ["validate", str(f)])
    assert shown.exit_code == 0 and "note: a local `lift3d run` of it on this machine (2 CPUs" in shown.output
    assert ") would refuse it" in shown.output
    # GPUs too, before Ray starts (QA: found only once Ray had started, leaving run.json behind)
    from pipeline.runner import local_gpus

    if local_gpus() >= 1:
        pytest.skip("this machine has a GPU")
    cfg["stages"]["metric_depth"]["resources"] = {"num_cpus": 0.5, "num_gpus": 1}
    f.write_text(yaml.safe_dump(cfg))
    res = runner.invoke(app, ["run", str(f), "--no-progress"])
    assert res.exit_code == 2 and "the config asks for resources this machine lacks:" in res.output, res.output
    assert "num_gpus" in res.output and not (tmp_path / "out").exists()


def test_the_error_line_of_a_listed_refusal_keeps_its_list():
    from pipeline.config import ConfigError
    from pipeline.runner import error_line

    e = ConfigError("the config asks for resources this Ray cluster lacks:\n  stages.x.resources.num_gpus=1")
    assert (
        error_line(e)
        == "ConfigError: the config asks for resources this Ray cluster lacks: stages.x.resources.num_gpus=1"
    )


def test_a_missing_root_a_folder_as_config_and_an_unwritable_output_say_what_they_are(tmp_path):
    """QA: `status /nonexist` said it "holds no lift3d run", `run configs/` "config file not found", and an
    output that cannot be made a bare "FileNotFoundError: ... '/proc/nope'"."""
    commands = (
        ["status"],
        ["status", "--failed"],
        ["report"],
        ["splits"],
        ["export", "--format", "ll3da", "--out", str(tmp_path / "x")],
    )
    for command in commands:
        res = runner.invoke(app, [command[0], str(tmp_path / "nowhere"), *command[1:]])
        assert res.exit_code == 2 and f"{tmp_path / 'nowhere'}: no such folder" in res.output, (command, res.output)
    (tmp_path / "empty").mkdir()  # `status --failed` listed nothing and exited 0: "no failures" to a script (QA)
    res = runner.invoke(app, ["status", str(tmp_path / "empty"), "--failed"])
    assert res.exit_code == 2 and "empty holds no lift3d run (no run.json)" in res.output, res.output
    (tmp_path / "cfgs").mkdir()
    (tmp_path / "cfgs" / "a.yaml").write_text("{}")
    res = runner.invoke(app, ["run", str(tmp_path / "cfgs")])
    assert (
        res.exit_code == 2 and "cfgs is a folder, not a config file; give one of its YAML files: a.yaml" in res.output
    )
    f = _manifest_config(tmp_path)  # /proc takes no new folder, even from root
    res = runner.invoke(app, ["run", str(f), "--set", "output=/proc/lift3d-nope", "--no-progress"])
    assert res.exit_code == 1 and "output /proc/lift3d-nope: cannot write the output root there" in res.output


def test_status_names_the_root_as_typed_in_its_failed_hint(tmp_path):
    """The hint read `(list them: lift3d status ROOT --failed)`, a placeholder (QA)."""
    from pipeline.commits import CommitLog, batch_key
    from pipeline.storage import open_root
    from pipeline.writer import write_run_json

    root = open_root(str(tmp_path / "out"))
    write_run_json(root, {"source": {"type": "folder", "path": str(tmp_path)}}, "0123456789abcdef", {})
    CommitLog(root).commit(batch_key(["a"]), [{"image_id": "a", "status": "failed", "reason": "decode: bad"}])
    res = runner.invoke(app, ["status", str(tmp_path / "out")])
    assert res.exit_code == 0 and f"(list them: lift3d status {tmp_path / 'out'} --failed)" in res.output


def test_a_sigterm_while_ray_starts_asks_the_run_to_stop_once_ray_has_started():
    """SIGTERMs sent all through ray.init (QA: one there aborted the driver with exit 134 and a C++
    "*** SIGTERM received" trace, or left Ray's agents running): the caller's handler sees them, Ray
    finishes starting, works, and stops cleanly."""
    import subprocess

    code = (
        "import os, signal, threading, time, ray\n"
        "from pipeline.runner import _signal_handlers_kept_in_ray_init\n"
        "seen = []\n"
        "signal.signal(signal.SIGTERM, lambda s, f: seen.append(s))\n"
        "done = threading.Event()\n"
        "def pester():\n"
        "    while not done.is_set():\n"
        "        os.kill(os.getpid(), signal.SIGTERM)\n"
        "        time.sleep(0.05)\n"
        "threading.Thread(target=pester, daemon=True).start()\n"
        "with _signal_handlers_kept_in_ray_init():\n"
        "    ray.init(address='local', num_cpus=1, include_dashboard=False, log_to_driver=False)\n"
        "done.set()\n"
        "assert ray.get(ray.remote(lambda: 7).remote()) == 7\n"
        "ray.shutdown()\n"
        "print('seen', len(seen))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180, cwd=REPO)
    assert done.returncode == 0, done.stdout + done.stderr
    assert int(done.stdout.split("seen ")[1]) > 5  # the signals came during the start and were the caller's
    assert "SIGTERM received" not in done.stderr, done.stderr


def test_version():
    from importlib.metadata import version

    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.output.strip() == f"lift3d {version('lift3d')}"
    assert "--version" in runner.invoke(app, ["--help"]).output


def test_a_ctrl_c_a_library_turned_into_another_exception_still_reads_as_a_ctrl_c(tmp_path, monkeypatch):
    """A Ctrl-C 1.5 s into `lift3d run` landed while `import ray.data` built its pydantic models:
    pydantic-core raised it as a SchemaError ("... KeyboardInterrupt: "), and the command reported an
    internal error, exit 3 (CI). Once the command's handler has seen the signal, such an exception
    ends the command as the Ctrl-C it is: one line, exit 130."""
    import pydantic_core

    from pipeline import cli, interrupts
    from pipeline.demo import demo_config

    cfg = tmp_path / "run.yaml"
    cfg.write_text(yaml.safe_dump(demo_config(tmp_path, tmp_path / "out")))
    disguised = pydantic_core.SchemaError('Error building "enum" validator:\n  KeyboardInterrupt: ')

    def quiet_ray_data():
        monkeypatch.setattr(interrupts, "_seen", True)  # what the handler does before it raises
        raise disguised

    monkeypatch.setattr(cli, "_quiet_ray_data", quiet_ray_data)
    monkeypatch.setattr(interrupts, "exit_without_finalising", False)
    res = runner.invoke(app, ["run", str(cfg), "--no-progress"])
    assert res.exit_code == 130, res.output
    assert "interrupted before the run started; nothing was lifted" in res.output
    assert "internal error" not in res.output and "Traceback" not in res.output
    assert interrupts.exit_without_finalising  # the process skips its finalisation, as for a plain Ctrl-C

    # Without the signal, the same exception is the bug it looks like.
    monkeypatch.setattr(cli, "_quiet_ray_data", lambda: (_ for _ in ()).throw(disguised))
    monkeypatch.setattr(interrupts, "_seen", False)
    res = runner.invoke(app, ["run", str(cfg), "--no-progress"])
    assert res.exit_code == 3 and "internal error (SchemaError), a bug" in res.output

    # Any command: once the signal was seen, an exception other than KeyboardInterrupt is the Ctrl-C.
    from pipeline import runner as pipeline_runner

    monkeypatch.setattr(pipeline_runner, "status", lambda *a, **k: (_ for _ in ()).throw(disguised))
    res = runner.invoke(app, ["status", str(tmp_path / "out")])
    assert res.exit_code == 3 and "internal error (SchemaError)" in res.output
    monkeypatch.setattr(interrupts, "_seen", True)
    res = runner.invoke(app, ["status", str(tmp_path / "out")])
    assert res.exit_code == 130 and res.output.strip() == "interrupted", res.output


def test_a_cluster_address_nothing_answers_at_is_said_in_one_line_without_a_class_name(tmp_path):
    """`run --address HOST:PORT` and `submit --address http://HOST:PORT` where nothing listens: exit 1 and
    lift3d's own line (it read "ConnectionError: cannot reach a Ray cluster ...", and submit gave Ray's
    bare "ConnectionError: Failed to connect to Ray at address: ...")."""
    import socket

    from pipeline.demo import demo_config

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed once the block ends: nothing listens there
    cfg = tmp_path / "run.yaml"
    cfg.write_text(yaml.safe_dump(demo_config(tmp_path, tmp_path / "out")))
    res = runner.invoke(app, ["run", str(cfg), "--address", f"127.0.0.1:{port}", "--no-progress"])
    assert res.exit_code == 1, res.output
    assert res.output.startswith(f"cannot reach a Ray cluster at 127.0.0.1:{port}: 127.0.0.1:{port} connection refused")
    assert "ConnectionError" not in res.output and not (tmp_path / "out").exists()
    res = runner.invoke(app, ["submit", str(cfg), "--address", f"http://127.0.0.1:{port}"])
    assert res.exit_code == 1, res.output
    last = res.output.strip().splitlines()[-1]
    assert last.startswith(f"no Ray dashboard answered at http://127.0.0.1:{port} (ConnectionError: "), last
    assert last.endswith("is the cluster up, and is that its dashboard's address (http://HEAD:8265)?")


def test_eval_refuses_a_ground_truth_url_in_its_own_words(tmp_path):
    """typer's Path read `--gt s3://b/gt.jsonl` as the local `s3:/b/gt.jsonl`: "ground-truth manifest not
    found: /cwd/s3:/b/gt.jsonl" (QA)."""
    res = runner.invoke(app, ["eval", str(_manifest_config(tmp_path)), "--gt", "s3://b/gt.jsonl"])
    assert res.exit_code == 2 and "--gt s3://b/gt.jsonl: give a local manifest file" in res.output, res.output


def test_ray_failing_under_the_run_is_one_line_not_a_bug(tmp_path, monkeypatch):
    """Under `ulimit -v` Ray's own start timed out, or its raylet died mid-run: a traceback and "internal
    error, a bug", exit 3 (QA). Both are one line naming the likely cause, exit 1."""
    import ray
    import ray.exceptions

    from pipeline import runner as run_module

    res = _run_stopped_by(ray.exceptions.LocalRayletDiedError(), tmp_path, monkeypatch)
    assert "stopped: Ray's raylet on this machine died under the run (LocalRayletDiedError)" in res.output
    assert "Traceback" not in res.output and "a bug" not in res.output

    def no_start(**_kw):
        raise Exception("The current node timed out during startup. This could happen because ...")  # noqa: TRY002

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", no_start)
    cfg = run_module.RunConfig.model_validate(yaml.safe_load(_manifest_config(tmp_path).read_text()))
    with pytest.raises(run_module.RayStartError, match=r"Ray could not start on this machine \(Exception: The current"):
        run_module.init_ray(cfg)
