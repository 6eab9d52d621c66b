"""Benchmark `lift3d index` (pipeline.coco_index.build_index) on a generated Objects365-sized JSON.

Writes a COCO instances JSON of ``--images`` images and about ``--boxes-per-image`` boxes each
(5…15, Objects365-like records), streamed to disk, never held in memory; then builds the index
in a fresh subprocess that does nothing else, and reports wall time, throughput and peak memory
(ru_maxrss of that subprocess, total and above its post-import baseline, and of this process).
``--in-process`` also runs the build here. The JSON and the index are deleted at the end unless
``--keep``.

    python scripts/bench_index.py                       # 1 M images, ~10 M boxes (~1.9 GB JSON)
    python scripts/bench_index.py --images 20000 --keep  # quick look
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _maxrss_bytes(who: int = resource.RUSAGE_SELF) -> int:
    return resource.getrusage(who).ru_maxrss * 1024  # Linux reports KiB


def write_json(path: Path, n_images: int, boxes_per_image: int, annotations_first: bool = False) -> int:
    """Write the synthetic JSON in chunks; return the number of boxes."""
    spread = 2 * (boxes_per_image // 2)  # boxes per image cycle over b - spread/2 … b + spread/2
    low = boxes_per_image - spread // 2

    def images() -> Iterator[str]:
        yield '"images": ['
        for start in range(1, n_images + 1, 10_000):
            ids = range(start, min(n_images, start + 9_999) + 1)
            yield ("" if start == 1 else ", ") + ", ".join(
                f'{{"height": 512, "id": {i}, "license": 5, "width": 769, '
                f'"file_name": "images/v1/patch{i % 16}/objects365_v1_{i:08d}.jpg", "url": ""}}'
                for i in ids
            )
        yield "]"

    counter = {"boxes": 0}

    def annotations() -> Iterator[str]:
        yield '"annotations": ['
        k = 0
        for start in range(1, n_images + 1, 2_000):
            parts = []
            for i in range(start, min(n_images, start + 1_999) + 1):
                for _ in range(low + (i * 7) % (spread + 1)):
                    k += 1
                    h = (k * 2654435761) % 4294967296
                    x, y = h / 4294967296 * 640, (h >> 7) / 33554432 * 480
                    w, hh = 8 + (h % 977) / 3, 6 + (h % 613) / 7
                    parts.append(
                        f'{{"id": {k}, "iscrowd": 0, "isfake": 0, "area": {w * hh}, "isreflected": 0, '
                        f'"bbox": [{x}, {y}, {w}, {hh}], "image_id": {i}, "category_id": {1 + h % 365}}}'
                    )
            yield ("" if start == 1 else ", ") + ", ".join(parts)
        counter["boxes"] = k
        yield "]"

    cats = '"categories": [' + ", ".join(f'{{"id": {c}, "name": "c{c}"}}' for c in range(1, 366)) + "]"
    blocks = [annotations, images] if annotations_first else [images, annotations]
    with path.open("w", buffering=8 << 20) as f:
        f.write("{")
        for n, block in enumerate(blocks):
            f.write(", " if n else "")
            for chunk in block():
                f.write(chunk)
        f.write(", " + cats + "}")
    return counter["boxes"]


def child(args: argparse.Namespace) -> None:
    """Only the build: imports, then build_index, reporting this process's own peak RSS."""
    sys.path.insert(0, str(ROOT))
    from pipeline.coco_index import build_index

    base = _maxrss_bytes()
    t0 = time.perf_counter()
    index = build_index(args.json, "/images", args.out, shard_images=args.shard_images, progress=True)
    wall = time.perf_counter() - t0
    print(json.dumps({"wall_s": wall, "maxrss": _maxrss_bytes(), "maxrss_base": base, "counts": index["counts"]}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--images", type=int, default=1_000_000)
    ap.add_argument("--boxes-per-image", type=int, default=10)
    ap.add_argument("--shard-images", type=int, default=100_000)
    ap.add_argument("--workdir", default="/tmp/lift3d-bench-index")
    ap.add_argument("--annotations-first", action="store_true", help="Put `annotations` before `images`.")
    ap.add_argument("--in-process", action="store_true", help="Also run the build in this process.")
    ap.add_argument("--keep", action="store_true", help="Keep the generated JSON and the index.")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--json", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return

    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    path = work / "instances.json"
    t0 = time.perf_counter()
    boxes = write_json(path, args.images, args.boxes_per_image, args.annotations_first)
    gen_s = time.perf_counter() - t0
    size = path.stat().st_size
    print(f"generated {path}: {args.images:,} images, {boxes:,} boxes, {size / 1e9:.2f} GB in {gen_s:.0f} s")

    out = work / "index"
    cmd = [sys.executable, __file__, "--child", "--json", str(path), "--out", str(out)]
    cmd += ["--shard-images", str(args.shard_images)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    sys.stderr.write(proc.stderr)
    if proc.returncode:
        raise SystemExit(f"build failed ({proc.returncode})")
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    index_bytes = sum(p.stat().st_size for p in out.iterdir())
    report = {
        "images": args.images,
        "boxes": boxes,
        "json_bytes": size,
        "shard_images": args.shard_images,
        "order": "annotations-first" if args.annotations_first else "images-first",
        "generate_s": round(gen_s, 1),
        "build_wall_s": round(got["wall_s"], 1),
        "boxes_per_s": round(boxes / got["wall_s"]),
        "images_per_s": round(args.images / got["wall_s"]),
        "json_mb_per_s": round(size / 1e6 / got["wall_s"], 1),
        "build_subprocess_maxrss_mb": round(got["maxrss"] / 1e6),
        "build_subprocess_maxrss_above_imports_mb": round((got["maxrss"] - got["maxrss_base"]) / 1e6),
        "index_bytes": index_bytes,
        "counts": got["counts"],
    }
    if args.in_process:
        sys.path.insert(0, str(ROOT))
        from pipeline.coco_index import build_index

        t0 = time.perf_counter()
        build_index(str(path), "/images", str(work / "index2"), shard_images=args.shard_images, progress=False)
        report["in_process_build_wall_s"] = round(time.perf_counter() - t0, 1)
        shutil.rmtree(work / "index2", ignore_errors=True)
    report["this_process_maxrss_mb"] = round(_maxrss_bytes() / 1e6)
    print(json.dumps(report, indent=1))
    if not args.keep:
        path.unlink()
        shutil.rmtree(out, ignore_errors=True)
        if not any(work.iterdir()):
            work.rmdir()


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    main()
