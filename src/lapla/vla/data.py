"""Frames -> model inputs. The frozen image tokenizer runs once per frame (its visual token ids are
cached for training); the rest of the sequence is built per sample.

Determinism: an epoch's order is a permutation seeded by (seed, epoch) (:class:`EpochSampler`,
whose epoch Lightning sets), and the VQA pairs of a sample are drawn with a generator seeded by
(seed, epoch, index), so a run resumed at an epoch boundary sees exactly the batches of an
uninterrupted one, whatever the number of DataLoader workers.
"""

from __future__ import annotations

from dataclasses import dataclass

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from lapla.data.route import ROUTE_POINTS
from lapla.data.shards import iter_frames
from lapla.vla.backbone import VisualTokenCache, black_views, frame_images, visual_token_ids
from lapla.vla.sequence import IGNORE, history_features, vqa_tokens

COLUMNS = [
    "sample_id",
    "images",
    "ego_history",
    "history_valid",
    "ego_future",
    "future_valid",
    "command",
    "vqa",
    "speed",
    "route",
    "route_valid",
]


@dataclass
class Encoded:
    sample_id: list[str]
    visual_ids: torch.Tensor  # (M, L_V) long
    hist_feat: torch.Tensor  # (M, P, 3)
    future: torch.Tensor  # (M, T, 3)
    future_valid: torch.Tensor  # (M, T) bool
    command: torch.Tensor  # (M,)
    vqa: list[list[tuple[str, str]]]
    route: torch.Tensor  # (M, ROUTE_POINTS, 2) ego frame
    route_valid: torch.Tensor  # (M,) bool

    def __len__(self):
        return len(self.sample_id)


def read_rows(root: str, split: str, limit: int = 0) -> list[dict]:
    rows = []
    for row in iter_frames(root, split, columns=COLUMNS):
        rows.append(row)
        if limit and len(rows) >= limit:
            break
    return rows


@torch.no_grad()
def encode_rows(
    rows: list[dict],
    backbone,
    image_size: int,
    history_steps: int,
    future_steps: int,
    blank: bool = False,
    chunk: int = 16,
) -> Encoded:
    """The rows' model inputs; each distinct view is tokenised once (:class:`VisualTokenCache`:
    a frame's views come back as the next frame's history views), the same ids as one by one.
    ``blank``: every view black (the camera check)."""
    cache = VisualTokenCache(size=max(1, sum(len(r["images"]) for r in rows)))

    def encode(views: list) -> torch.Tensor:
        return visual_token_ids(backbone, frame_images(views, image_size))

    vis = []
    for s in range(0, len(rows), chunk):
        part = rows[s : s + chunk]
        views = [im for r in part for im in r["images"]]
        if blank:
            views = black_views(views)
        vis.append(cache.ids(views, encode).view(len(part), -1))
    p, f = history_steps + 1, future_steps
    return Encoded(
        sample_id=[r["sample_id"] for r in rows],
        visual_ids=torch.cat(vis) if vis else torch.zeros(0, 0, dtype=torch.long),
        hist_feat=torch.from_numpy(
            np.stack(
                [
                    history_features(np.asarray(r["ego_history"], np.float32).reshape(p, 3), r["history_valid"])
                    for r in rows
                ]
            )
        ),
        future=torch.tensor(np.stack([np.asarray(r["ego_future"], np.float32).reshape(f, 3) for r in rows])),
        future_valid=torch.tensor(np.stack([np.asarray(r["future_valid"], bool) for r in rows])),
        command=torch.tensor([int(r["command"]) for r in rows], dtype=torch.long),
        vqa=[[(qa["question"], qa["answer"]) for qa in r["vqa"]] for r in rows],
        route=torch.tensor(
            np.stack([np.asarray(r["route"], np.float32).reshape(ROUTE_POINTS, 2) for r in rows])
            if rows
            else np.zeros((0, ROUTE_POINTS, 2), np.float32)
        ),
        route_valid=torch.tensor([bool(r["route_valid"]) for r in rows], dtype=torch.bool),
    )


class EpochSampler(Sampler):
    """Yields ``epoch * n + index`` keys: a (seed, epoch)-seeded permutation (or the identity).

    With ``world > 1`` (DDP), rank ``rank`` takes every ``world``-th key of the same order, from its
    rank on, so ``world`` ranks with per-rank batch ``b`` see together exactly the batches of one
    process with batch ``world * b``. ``even`` (training) first drops the tail that would leave
    the ranks with unequal step counts."""

    def __init__(self, n: int, seed: int, shuffle: bool, rank: int = 0, world: int = 1, even: bool = False):
        self.n, self.seed, self.shuffle, self.epoch = n, seed, shuffle, 0
        self.rank, self.world, self.even = rank, world, even

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self):
        if self.world == 1:
            return self.n
        return self.n // self.world if self.even else len(range(self.rank, self.n, self.world))

    def __iter__(self):
        order = (
            torch.randperm(self.n, generator=torch.Generator().manual_seed(self.seed * 100_003 + self.epoch))
            if self.shuffle
            else torch.arange(self.n)
        )
        keys = self.epoch * self.n + order
        if self.world > 1:
            if self.even:
                keys = keys[: (self.n // self.world) * self.world]
            keys = keys[self.rank :: self.world]
        return iter(keys.tolist())


def recovery_profile(future_steps: int, dt: float, recovery_s: float) -> torch.Tensor:
    """s(t) at the future steps t = dt .. F dt: the share of a sideways offset the ego has taken
    back by then, a smoothstep from 0 (now) to 1 at ``recovery_s``."""
    u = (torch.arange(1, future_steps + 1, dtype=torch.float32) * dt / recovery_s).clamp(max=1.0)
    return u * u * (3 - 2 * u)


def lateral_shift(route: torch.Tensor, future: torch.Tensor, offset: float, profile: torch.Tensor):
    """The sample as if the ego stood ``offset`` metres to its left (negative: right) of where it
    was, on a path parallel to its own (so the history's displacements are unchanged): the route
    (anchored at the lane's centre) appears ``offset`` to the right, and the expert's future, which
    ends on the recorded path, starts at the ego and takes the offset back along ``profile``:
    ``y'_t = y_t - offset * s(t)``. The loss reads the future's positions only; its headings stay.
    Returns (route', future')."""
    route = route.clone()
    route[:, 1] -= offset
    future = future.clone()
    future[:, 1] -= offset * profile
    return route, future


def lateral_shift_error(layout) -> str:
    """Why ``vla.train.lateral_shift_m`` > 0 cannot train on this dataset ("" when it can)."""
    anchor = getattr(layout, "route_anchor", None)
    if anchor == "lane":
        return ""
    return (
        f"vla.train.lateral_shift_m > 0 needs a dataset whose route starts at the lane's centre "
        f"(extract.metadrive.route_anchor: lane); this one has route_anchor = {anchor}: with the ego "
        f"anchor a sideways offset never shows in the route"
    )


class VLADataset(Dataset):
    """Encoded frames as training samples. With ``shift`` = (max offset m, share, profile s(t)),
    a ``share`` of the samples (drawn per sample and epoch from the seed) get a sideways offset
    drawn uniformly from [-m, m] (:func:`lateral_shift`; samples with no valid route are left as
    they are)."""

    def __init__(
        self,
        enc: Encoded,
        tokenizer,
        seed: int,
        vqa_pairs: int,
        vqa_max_tokens: int,
        with_vqa: bool,
        shift: tuple[float, float, torch.Tensor] | None = None,
    ):
        self.enc, self.tok, self.seed = enc, tokenizer, seed
        self.vqa_pairs, self.vqa_max_tokens, self.with_vqa = vqa_pairs, vqa_max_tokens, with_vqa
        self.shift = shift

    def __len__(self):
        return len(self.enc)

    def __getitem__(self, key: int) -> dict:
        n = len(self.enc)
        epoch, i = divmod(int(key), n)
        e = self.enc
        item = {
            "visual_ids": e.visual_ids[i],
            "hist_feat": e.hist_feat[i],
            "future": e.future[i],
            "future_valid": e.future_valid[i],
            "command": e.command[i],
            "route": e.route[i],
            "route_valid": e.route_valid[i],
            "index": i,
        }
        if self.shift is not None and bool(e.route_valid[i]):
            most, share, profile = self.shift
            rng = np.random.default_rng([self.seed, epoch, i, 1])  # its own stream (VQA draws from another)
            if rng.random() < share:
                offset = float(rng.uniform(-most, most))
                item["route"], item["future"] = lateral_shift(e.route[i], e.future[i], offset, profile)
        if self.with_vqa:
            pairs = e.vqa[i]
            rng = np.random.default_rng([self.seed, epoch, i])
            pick = rng.choice(len(pairs), size=min(self.vqa_pairs, len(pairs)), replace=False) if pairs else []
            ids, labels = vqa_tokens(self.tok, [pairs[j] for j in pick], self.vqa_max_tokens)
            item["vqa_ids"], item["vqa_labels"] = ids, labels
        return item


def make_collate(pad_id: int):
    def collate(items: list[dict]) -> dict:
        out = {
            k: torch.stack([it[k] for it in items])
            for k in ("visual_ids", "hist_feat", "future", "future_valid", "command", "route", "route_valid")
        }
        out["index"] = torch.tensor([it["index"] for it in items])
        if "vqa_ids" in items[0]:
            n = max(len(it["vqa_ids"]) for it in items)
            ids = torch.full((len(items), n), pad_id, dtype=torch.long)
            labels = torch.full((len(items), n), IGNORE, dtype=torch.long)
            mask = torch.zeros((len(items), n), dtype=torch.long)
            for r, it in enumerate(items):
                k = len(it["vqa_ids"])
                ids[r, :k] = torch.tensor(it["vqa_ids"], dtype=torch.long)
                labels[r, :k] = torch.tensor(it["vqa_labels"], dtype=torch.long)
                mask[r, :k] = 1
            out.update(vqa_ids=ids, vqa_labels=labels, vqa_mask=mask)
        return out

    return collate


class VLADataModule(L.LightningDataModule):
    """Train/val loaders over encoded frames (see :func:`encode_rows`). While a multi-process
    Trainer fits, each rank's loaders hold its shard of the epoch (:class:`EpochSampler`; the
    Trainer runs with ``use_distributed_sampler=False``); outside it they hold every frame."""

    def __init__(self, train: Encoded, val: Encoded, tokenizer, params, seed: int, layout=None):
        super().__init__()
        self.train_enc, self.val_enc, self.tok, self.params, self.seed = train, val, tokenizer, params, seed
        t = params.train
        self.shift = None
        if t.lateral_shift_m > 0 and t.lateral_shift_share > 0:
            if layout is None or getattr(layout, "route_anchor", "ego") != "lane":
                raise ValueError(lateral_shift_error(layout))
            profile = recovery_profile(layout.future_steps, layout.dt, t.lateral_shift_recovery_s)
            self.shift = (t.lateral_shift_m, t.lateral_shift_share, profile)
        self.rank, self.world = 0, 1

    def setup(self, stage: str) -> None:
        if self.trainer is not None:
            self.rank, self.world = self.trainer.global_rank, self.trainer.world_size

    def teardown(self, stage: str) -> None:
        self.rank, self.world = 0, 1

    def _loader(self, enc: Encoded, train: bool) -> DataLoader:
        t = self.params.train
        ds = VLADataset(
            enc,
            self.tok,
            self.seed,
            self.params.vqa_pairs,
            self.params.vqa_max_tokens,
            with_vqa=train and self.params.uses_vqa,
            shift=self.shift if train else None,
        )
        workers = t.num_workers
        sampler = EpochSampler(len(ds), self.seed, shuffle=train, rank=self.rank, world=self.world, even=train)
        return DataLoader(
            ds,
            batch_size=t.batch_size,
            sampler=sampler,
            drop_last=train and len(ds) >= t.batch_size,
            num_workers=workers,
            persistent_workers=False,
            collate_fn=make_collate(self.tok.pad_token_id),
            worker_init_fn=_seed_worker if workers else None,
        )

    def train_dataloader(self):
        return self._loader(self.train_enc, True)

    def val_dataloader(self):
        return self._loader(self.val_enc, False)


def _seed_worker(worker_id: int) -> None:
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
