"""Write ArrayRecord shards of crop records: `python -m sgf_jax.data.prepare`.

    python -m sgf_jax.data.prepare --split train --out ROOT/train [--num 10000] \\
        [--config configs/FILE.py[:variant]] [--config.KEY=VALUE ...] [--num-workers 2]
    python -m sgf_jax.data.prepare --source synth --split train --num 10000 --out /tmp/shards/train \\
        [--cube-mm 200] [--num-workers 2] [--records-per-shard 1000] [--arg width=320 ...]

The first form writes the shards of a training config's data (default: the default run's,
configs/synth.py:tiny): its source, the source's settings (image size, object sphere level, dataset
settings) and data.cube_mm, so that `python -m sgf_jax.train --config SAME
--config.data.source=shards --config.data.root=ROOT` trains on the frames the config would read.
The second names a source and its constructor arguments directly.

What is stored: the output of the augmentation-independent first stage of the transform chain
(`transforms.crop_frame`: the points inside the cube as int16 cube-frame coordinates plus the
targets in the cube frame), not finished examples. Training still needs augmentation, which acts
on the points and the meshes, so finished (voxelised) examples could not be augmented; raw frames
would repeat the back-projection and carry 640 x 480 depth images (1.2 MB) instead of ~100 KB.
The grids are not fixed at prepare time: the same shards serve the tiny (32/16) and paper (88/44)
configs. Only cube_mm and the reference-point rule are baked in (recorded in meta.json and checked
by the loader). Frames whose crop holds fewer than --min-points points are skipped (counted in
meta.json), raise, or are kept flagged (`--on-empty keep`, for evaluation shards: the loader then
applies the reading config's data.on_empty to them, so training still skips them by default).
A prepare that was killed or met a full disk goes on after its last complete shard when run again
with the same settings (progress.json; the dataset may have moved: its location is not a setting,
its frame list is); meta.json, written last, marks the folder complete.
"""
from __future__ import annotations

import argparse
import sys

import grain.python as grain
import numpy as np
from tqdm import tqdm

from sgf_jax import config as config_lib
from sgf_jax.data import cli, shards, sources
from sgf_jax.data.pipeline import (EndsWithParent, close_grain_iterator, release_shared_memory,
                                   stable_repr, without_locations)
from sgf_jax.data.transforms import EmptyCropError, TransformConfig, crop_frame, skip_marker
from sgf_jax.io.files import DataFileError, unwritable_folder


class _Range:
    """Records start..stop-1 of a source (picklable for grain workers)."""

    def __init__(self, source, start: int, stop: int):
        self.source, self.start, self.stop = source, start, stop

    def __len__(self):
        return self.stop - self.start

    def __getitem__(self, index):
        return self.source[self.start + index]

    def __repr__(self):
        return f"_Range({self.source!r}, {self.start}, {self.stop})"


class NoRecordsError(ValueError):
    """Every frame was skipped: there is nothing to write."""


class CropOp(EndsWithParent, grain.MapTransform):
    """frame -> crop record, or a skip marker for an empty crop (module level: picklable)."""

    def __init__(self, cfg: TransformConfig):
        self.cfg = cfg

    def map(self, frame):
        if "_skipped" in frame:
            return frame
        try:
            return crop_frame(frame, self.cfg)
        except EmptyCropError as e:
            if self.cfg.on_empty == "skip":  # marked, so prepare counts it apart from bad frames
                return {**skip_marker(frame.get("frame_id"), str(e)), "_empty_crop": np.int32(1)}
            raise


def prepare(source, out_dir, num: int | None = None, cfg: TransformConfig = TransformConfig(on_empty="skip"),
            num_workers: int = 0, records_per_shard: int = 1000, meta: dict | None = None,
            progress: bool = True, read_threads: int = 0, identity: dict | None = None) -> dict:
    """Crop the first `num` frames of `source` into shards under `out_dir`; -> the written meta.json dict.

    Frames are written in index order; empty crops are skipped (counted in meta['skipped']), raise,
    or are written flagged `_few_points` (counted in meta['few_point_frames']), by cfg.on_empty.
    ``read_threads``: grain's reader threads per process; 0 (as the training pipeline's
    DataConfig.read_threads) reads in the worker itself: this chain is CPU-bound, threads only
    contend for the GIL (benchmarks/data.py (e)).

    Resumable: each shard, once complete, is recorded in out_dir/progress.json (with the frames
    read so far and the counts), so a prepare that was killed or met a full disk goes on, called
    again with the same settings, after its last complete shard; with other settings it is
    refused (shards.PrepareMismatchError), naming what differs (`_resume_identity`: ``identity``,
    default ``meta``, but the locations; the crop settings, the frame count, the shard size, the
    source's fingerprint). meta.json, written last, marks the folder complete and progress.json
    goes.
    """
    if getattr(source, "kind", "frame") != "frame":
        raise ValueError(f"prepare: source {source!r} does not yield frames (kind={source.kind!r})")
    n = len(source) if num is None else int(num)
    if not 0 < n <= len(source):
        raise ValueError(f"prepare: --num {num}: expected 1..{len(source)} (the source's length)")
    settings = shards.prepare_settings(_resume_identity(meta if identity is None else identity, source),
                                       cfg, n, records_per_shard)
    done = shards.read_progress(out_dir, settings)  # None: from the first frame
    start = done["frames_read"] if done else 0
    counts = {"skipped": 0, "empty_crops": 0, "skip_reasons": [], "nan_frames": 0, "few_point_frames": 0,
              **(done["counts"] if done else {})}  # (empty_crops: not in a progress.json before it was)
    if done:
        print(f"prepare {out_dir}: resuming after shard {done['shards_done']} of "
              f"{-(-n // records_per_shard)}, at frame {start} of {n}", file=sys.stderr)
    sampler = grain.IndexSampler(num_records=n - start, shard_options=grain.NoSharding(), shuffle=False,
                                 num_epochs=1, seed=0)
    read = grain.ReadOptions(num_threads=read_threads, prefetch_buffer_size=64 if read_threads else 0)
    loader = grain.DataLoader(data_source=_Range(source, start, n), sampler=sampler, operations=[CropOp(cfg)],
                              worker_count=num_workers, shard_options=grain.NoSharding(),
                              read_options=read)
    it, bar = iter(loader), None
    try:
        with shards.ShardWriter(out_dir, n, records_per_shard,
                                shards_done=done["shards_done"] if done else 0) as writer:
            bar = tqdm(it, total=n, initial=start, desc=f"prepare {out_dir}", unit="frame",
                       disable=not progress)
            for position, record in enumerate(bar, start + 1):  # frames read so far
                # a worker's record arrives in shared memory (grain's SharedMemoryArray): plain copies,
                # so none of it outlives this loop (release_shared_memory below frees the rest)
                record = {k: np.array(v) if isinstance(v, np.ndarray) and type(v) is not np.ndarray
                          else v for k, v in record.items()}
                if "_skipped" in record:
                    counts["skipped"] += 1
                    counts["empty_crops"] += int(record.get("_empty_crop", 0))
                    counts["skip_reasons"] = (counts["skip_reasons"] + [str(record.get("_reason"))])[-5:]
                    bar.set_postfix(skipped=counts["skipped"])
                    continue
                counts["nan_frames"] += int(record["_nan_pixels"]) > 0
                counts["few_point_frames"] += int(record["_few_points"])
                if writer.write(record):  # a shard complete: a resume starts after it
                    shards.write_progress(out_dir, settings, position, writer.count // records_per_shard,
                                          counts)
            if writer.count == 0:  # shards of nothing: no meta.json (it would mark the folder done)
                shards.remove_progress(out_dir)
                raise NoRecordsError(f"prepare {out_dir}: none of the {n} frames gave a record: "
                                     f"{skipped_summary(counts, cfg.min_points)}; nothing was "
                                     f"written (a lower --min-points, another --center or "
                                     f"data.cube_mm?)")
            info = dict(meta or {}, cube_mm=cfg.cube_mm, center=cfg.center, min_points=cfg.min_points,
                        on_empty=cfg.on_empty, **counts, num_frames_read=n,
                        hand_model_name=getattr(source, "hand_model_name", "unknown"))
            writer.close(info, source.hand_faces, source.obj_faces, sources.source_hand(source))
        shards.remove_progress(out_dir)
    finally:  # also when a write fails: the workers stop now, not at exit
        close_grain_iterator(it)
        del it, loader, bar
        if num_workers:
            release_shared_memory()  # the workers' last records, not left for the exit to report
    return shards.read_meta(out_dir)[0]


def skipped_summary(meta: dict, min_points: int) -> str:
    """The account of the frames not written (meta.json's counts): 'N frames skipped: E with fewer
    than M points in the crop, B unreadable or incomplete (...)', and the crops kept with few
    points."""
    empty = meta.get("empty_crops", 0)
    bad = meta["skipped"] - empty
    why = ([f"{empty} with fewer than {min_points} points in the crop"] if empty else []) + (
        [f"{bad} unreadable or incomplete (the dataset's bad frames, in the warnings above)"] if bad else [])
    kept = (f", {meta['few_point_frames']} kept with fewer than {min_points} points"
            if meta.get("few_point_frames") else "")
    return f"{meta['skipped']} frames skipped" + (f": {', '.join(why)}" if why else "") + kept


def _resume_identity(identity: dict | None, source) -> dict:
    """What a part-written folder must have been prepared with to be resumed (beside the crop
    settings): ``identity`` (the command's: the source's name, split and constructor arguments)
    but the locations the source reads (`pipeline.without_locations`: the same dataset under
    another or differently spelled root resumes), plus the source's fingerprint of the frames it
    reads where it has one (HO-3D's and DexYCB's frame lists), so that other frames under the
    same settings do not."""
    key = without_locations(dict(identity or {}))
    fingerprint = getattr(source, "fingerprint", None)
    if fingerprint is not None:
        key["source_fingerprint"] = fingerprint
    return key


def _parse_args(argv):
    p = argparse.ArgumentParser(prog="python -m sgf_jax.data.prepare",
                                description=__doc__.split("\nWhat is stored")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    cli.add_source_arguments(p, "the shards of this training config's data", frames_only=True)
    p.add_argument("--split", default="train")
    p.add_argument("--num", type=config_lib.count(1), default=None, help="first N frames (default: all)")
    p.add_argument("--out", required=True, help="output directory (must not hold shards already)")
    p.add_argument("--center", default="auto", choices=["auto", "wrist_corners", "frame"])
    p.add_argument("--min-points", type=config_lib.count(0), default=TransformConfig.min_points)
    p.add_argument("--on-empty", default="skip", choices=["skip", "raise", "keep"],
                   help="a crop with fewer than --min-points points: skipped, an error, or kept "
                        "flagged (evaluation shards: every frame; readers apply their data.on_empty)")
    p.add_argument("--num-workers", type=config_lib.count(0), default=0)
    p.add_argument("--records-per-shard", type=config_lib.count(1), default=1000)
    return cli.parse(p, argv)


def main(argv=None) -> int:
    args = _parse_args(sys.argv[1:] if argv is None else argv)
    why = unwritable_folder(args.out)  # before the source is opened (a dataset's lists, objects)
    if why:
        print(f"error: --out {args.out}: {why}", file=sys.stderr)
        return 2
    chosen = cli.open_source(args, args.split, frames_only=True)
    if args.num is not None and args.num > len(chosen.source):
        print(f"error: --num {args.num}: the source has {len(chosen.source)} frames in split "
              f"{args.split!r}", file=sys.stderr)
        return 2
    try:
        cfg = TransformConfig(cube_mm=chosen.cube_mm, center=args.center, min_points=args.min_points,
                              on_empty=args.on_empty)
    except ValueError as err:  # data.cube_mm of a config
        print(f"error: {err} (the data settings: data.*)", file=sys.stderr)
        return 2
    try:
        meta = prepare(chosen.source, args.out, args.num, cfg, num_workers=args.num_workers,
                       records_per_shard=args.records_per_shard,
                       meta={"source": chosen.name, "split": args.split, **chosen.described,
                             "source_repr": stable_repr(chosen.source, args.split, chosen.kwargs)},
                       # the source's settings, not how the config was named or what else it set
                       identity={"source": chosen.name, "split": args.split,
                                 "source_kwargs": repr(chosen.kwargs)})
    except (shards.ShardWriteError, NoRecordsError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except (shards.PrepareMismatchError, FileExistsError, DataFileError) as err:  # a folder of
        print(f"error: {err}", file=sys.stderr)  # other shards, an unreadable progress.json
        return 2
    print(f"wrote {meta['num_records']} records in {len(meta['shards'])} shards to {args.out}; "
          f"{skipped_summary(meta, args.min_points)}, {meta['nan_frames']} frames had NaN depth "
          f"(treated as missing)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
