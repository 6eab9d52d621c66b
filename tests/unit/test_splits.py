"""`lift3d splits`: Pointcept split files of a root's committed scenes."""

import glob
import json
import os

import numpy as np
import pytest
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.splits import held_out, write_splits
from pipeline.writer import scene_dir
from tests.unit.test_export import committed_root, labelled_scene


def pointcept_data_list(data_root: str, split: str) -> list[str]:
    """Pointcept's DefaultDataset.get_data_list for one split, as upstream states it
    (Pointcept/Pointcept pointcept/datasets/defaults.py): a file holds a JSON list of scene paths
    relative to data_root; anything else is a folder whose children are globbed."""
    if os.path.isfile(os.path.join(data_root, split)):
        with open(os.path.join(data_root, split)) as f:
            return [os.path.join(data_root, d) for d in json.load(f)]
    return glob.glob(os.path.join(data_root, split, "*"))


def test_split_files_list_the_committed_scenes_as_pointcept_reads_them(tmp_path):
    done = [labelled_scene(f"coco/{i}.jpg", n=40, seed=i) for i in range(30)]
    killed = [labelled_scene("coco/killed.jpg", n=40)]  # written, never committed
    committed_root(tmp_path / "r", done, uncommitted=killed)
    root = str(tmp_path / "r")

    # The glob Pointcept falls back to does not fit a root: scenes/ holds hash-prefix folders, and
    # scenes/* also picks up the killed write.
    assert all(not os.path.exists(os.path.join(p, "coord.npy")) for p in pointcept_data_list(root, "scenes"))
    assert os.path.join(root, scene_dir("coco/killed.jpg")) in pointcept_data_list(root, "scenes/*")

    written = write_splits(root, val=0.2)
    assert written["splits/all.json"] == 30 and written["splits/train.json"] + written["splits/val.json"] == 30
    listed = pointcept_data_list(root, "splits/all.json")
    assert sorted(listed) == sorted(os.path.join(root, scene_dir(s["image_id"])) for s in done)
    for path in listed:  # each entry is a scene folder DefaultDataset.get_data loads
        coord = np.load(os.path.join(path, "coord.npy"))
        assert coord.dtype == np.float32 and coord.shape == (40, 3)
    train = set(pointcept_data_list(root, "splits/train.json"))
    val = set(pointcept_data_list(root, "splits/val.json"))
    assert not train & val and train | val == set(listed)
    assert {os.path.join(root, scene_dir(s["image_id"])) for s in done if held_out(s["image_id"], 0.2)} == val
    assert 0 < len(val) < 15  # about a fifth of 30


def test_a_growing_root_moves_no_scene_between_train_and_val(tmp_path):
    first = [labelled_scene(f"d/{i}", n=10, seed=i) for i in range(200)]
    committed_root(tmp_path / "a", first)
    write_splits(str(tmp_path / "a"), val=0.1)
    val_before = json.loads((tmp_path / "a/splits/val.json").read_text())
    more = first + [labelled_scene(f"d/{i}", n=10, seed=i) for i in range(200, 400)]
    committed_root(tmp_path / "b", more)  # the same images and 200 more
    write_splits(str(tmp_path / "b"), val=0.1)
    val_after = json.loads((tmp_path / "b/splits/val.json").read_text())
    assert set(val_before) <= set(val_after) and len(val_after) > len(val_before)
    assert 0.05 < len(val_after) / 400 < 0.15
    # A rerun without --val keeps the last split's share (it removed train.json and val.json without a
    # word, QA); --val 0 writes all.json only, and says it removed the earlier pair.
    notes: list[str] = []
    assert write_splits(str(tmp_path / "b"), notes=notes) == {
        "splits/all.json": 400, "splits/train.json": 400 - len(val_after), "splits/val.json": len(val_after)
    }  # fmt: skip
    assert notes == [
        "note: --val 0.1, the share of this root's last split (splits/share.json); --val 0 for all.json only"
    ]
    assert json.loads((tmp_path / "b/splits/val.json").read_text()) == val_after
    notes = []
    write_splits(str(tmp_path / "b"), val=0, notes=notes)
    assert sorted(p.name for p in (tmp_path / "b/splits").iterdir()) == ["all.json", "share.json"]
    assert notes == [
        "note: removed splits/train.json and splits/val.json of an earlier --val split: they would not match all.json"
    ]
    assert write_splits(str(tmp_path / "b")) == {"splits/all.json": 400}  # the share is now 0


def test_cli(tmp_path):
    committed_root(tmp_path / "r", [labelled_scene(f"x/{k}", n=10) for k in range(8)])
    res = CliRunner().invoke(app, ["splits", str(tmp_path / "r"), "--val", "0.5"])
    assert res.exit_code == 0, res.output
    assert 'split="splits/train.json"' in res.output and "splits/val.json" in res.output
    bad = CliRunner().invoke(app, ["splits", str(tmp_path / "none")])
    assert bad.exit_code == 2 and "none: no such folder" in bad.output
    assert CliRunner().invoke(app, ["splits", str(tmp_path / "r"), "--val", "1"]).exit_code == 2
    with pytest.raises(ValueError, match="--val"):
        write_splits(str(tmp_path / "r"), val=-0.1)
    res = CliRunner().invoke(app, ["splits", f"file://{tmp_path / 'r'}"])
    assert f'Pointcept: data_root="{tmp_path / "r"}"' in res.output  # a path Pointcept opens, no file:// (QA)
    # A root given relative is shown absolute: Pointcept's config runs from a working directory of its own.
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp_path)
        res = CliRunner().invoke(app, ["splits", "r"])
    assert res.exit_code == 0 and f'Pointcept: data_root="{tmp_path / "r"}"' in res.output, res.output
    # A root on an object store: Pointcept reads data_root with os.path and np.load (QA)
    committed_root(f"memory://splits-{os.getpid()}/r", [labelled_scene("x/1", n=10)])
    res = CliRunner().invoke(app, ["splits", f"memory://splits-{os.getpid()}/r"])
    assert res.exit_code == 0, res.output
    assert "Pointcept reads local files: copy or mount memory://" in res.output
    assert "data_root=THAT_FOLDER" in res.output


def test_no_split_file_lists_no_scene(tmp_path):
    """QA: a root where every image failed got empty all/train/val.json (exit 0), which Pointcept's
    loader fails on when training starts; and a --val too small for a root left val.json empty."""
    from pipeline.storage import open_root
    from pipeline.writer import write_run_json

    write_run_json(open_root(str(tmp_path / "none")), {"source": {"type": "folder", "path": "imgs"}}, "0" * 16, {})
    res = CliRunner().invoke(app, ["splits", str(tmp_path / "none")])
    assert res.exit_code == 2 and "has no committed scenes yet" in res.output
    assert not (tmp_path / "none" / "splits").exists()
    committed_root(tmp_path / "one", [labelled_scene("x/1", n=10)])
    side = "val" if held_out("x/1", 0.5) else "train"
    other = "train" if side == "val" else "val"
    with pytest.raises(ValueError, match=f"splits/{other}.json would list no scene \\(1 committed, --val 0.5\\)"):
        write_splits(str(tmp_path / "one"), val=0.5)
    assert not (tmp_path / "one" / "splits").exists()


def test_a_committed_scene_whose_folder_is_gone_is_left_out_with_a_note(tmp_path):
    """Pointcept's loader fails on a listed folder that is not there (QA: a scene deleted by hand was
    still listed); on a local root such scenes are left out, and the command says which."""
    import shutil

    done = [labelled_scene(f"coco/{i}.jpg", n=20, seed=i) for i in range(5)]
    committed_root(tmp_path / "r", done)
    shutil.rmtree(tmp_path / "r" / scene_dir("coco/3.jpg"))
    notes: list[str] = []
    assert write_splits(str(tmp_path / "r"), notes=notes) == {"splits/all.json": 4}
    listed = json.loads((tmp_path / "r/splits/all.json").read_text())
    assert scene_dir("coco/3.jpg") not in listed and len(listed) == 4
    assert notes == [
        "note: 1 committed scene(s) miss their folder or point files (color.npy, coord.npy, instance.npy, normal.npy, "
        "segment.npy: deleted or moved?) and are left out: coco/3.jpg; `lift3d status` still counts them as done"
    ]
    # One point file gone is enough (QA: Pointcept fills a missing instance.npy with −1 without a word)
    os.remove(tmp_path / "r" / scene_dir("coco/1.jpg") / "instance.npy")
    notes = []
    assert write_splits(str(tmp_path / "r"), notes=notes) == {"splits/all.json": 3}
    assert (
        notes[0].startswith("note: 2 committed scene(s) miss their folder or point files") and "coco/1.jpg" in notes[0]
    )
    res = CliRunner().invoke(app, ["splits", str(tmp_path / "r")])
    assert res.exit_code == 0 and "left out: coco/1.jpg, coco/3.jpg" in res.output and "3 scenes" in res.output
    for s in done:  # one point file gone from every folder: said as that, not "the folders are gone" (review)
        (tmp_path / "r" / scene_dir(s["image_id"]) / "segment.npy").unlink(missing_ok=True)
    with pytest.raises(ValueError, match="all 5 committed scenes miss their folder or point files"):
        write_splits(str(tmp_path / "r"))
    notes = []
    (tmp_path / "r" / scene_dir("coco/3.jpg")).mkdir(parents=True)
    for name in ("coord", "color", "normal", "segment", "instance"):
        (tmp_path / "r" / scene_dir("coco/3.jpg") / f"{name}.npy").write_bytes(b"")
    assert write_splits(str(tmp_path / "r"), notes=notes) == {"splits/all.json": 1}
    assert "(instance.npy, segment.npy: deleted or moved?)" in notes[0]  # the files that are missing
    for s in done:
        shutil.rmtree(tmp_path / "r" / scene_dir(s["image_id"]), ignore_errors=True)
    with pytest.raises(ValueError, match="all 5 committed scenes miss their folder or point files"):
        write_splits(str(tmp_path / "r"))


def test_an_unreadable_index_part_is_named_by_splits_report_and_export(tmp_path):
    """A damaged index/ part failed splits, report and export with Arrow's 'Parquet magic bytes not found
    in footer' and no file name (QA); the message names the file and what to do."""
    from pipeline.export import export
    from pipeline.report import report

    committed_root(tmp_path / "r", [labelled_scene("coco/1.jpg", n=20)])
    (part,) = (tmp_path / "r" / "index").glob("*.parquet")
    part.write_bytes(b"garbage\n")
    for call in (
        lambda: write_splits(str(tmp_path / "r")),
        lambda: report(str(tmp_path / "r"), progress=False),
        lambda: export(str(tmp_path / "r"), str(tmp_path / "out"), "ll3da"),
    ):
        with pytest.raises(ValueError, match=rf"{part} is unreadable \(.*\)\. Restore it from a backup; or move it"):
            call()
    res = CliRunner().invoke(app, ["splits", str(tmp_path / "r")])
    assert res.exit_code == 2 and f"{part} is unreadable" in res.output
