"""Every episode seed a block uses, from one registry: one named range per use.

A seed decides the cell's randomized draw (fixture pose, calibration error, physics). The
verdict rests on evaluation seeds that nothing was fitted, selected or tuned on, so each use
has its own range and the ranges never overlap (`tests/test_seeds.py` checks both):

    use         range                         who
    evaluate    evaluation, regression        the verdict's arms (unassisted and supervised), Stage B
    select      validation, shadow            checkpoint selection, Stage C
    fit         training, demos, tuning,      RL's actors, demo recording, CMA-ES rollouts and
                tuning-stability, probe,      their stability check, the touch probe's validation,
                competence, corrections,      the arms' competence checks and their corrections,
                reward-frames                 the reward classifier's frames
    check       cell-check                    `hil cell check`'s success table

A range's `seed(i, block_seed)` is `start + block_seed * stride + i`: per-block ranges
(training, demos, reward frames) keep blocks of different seeds apart; shared ranges
(stride 0) give every arm of every block the same episodes, so they compare paired.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["SeedRange", "SEEDS", "seed_range", "MAX_BLOCK_SEED", "uses", "overlapping"]

MAX_BLOCK_SEED = 999  # block.seed must lie in [0, MAX_BLOCK_SEED] (`hil.config` refuses others)


@dataclass(frozen=True)
class SeedRange:
    """Seeds [start, start + size) for one use; `stride` > 0 splits it per block seed."""

    name: str
    use: str  # "evaluate" | "select" | "fit" | "check"
    start: int
    size: int
    stride: int = 0  # per block seed; 0: shared by every block
    what: str = ""

    @property
    def keys(self) -> int:
        """How many block (or classifier) seeds the range holds."""
        return self.size // self.stride if self.stride else 1

    def seed(self, i: int, block_seed: int = 0) -> int:
        """The i-th seed of this range for a block; IndexError past the range's capacity."""
        per_block = self.stride or self.size
        if not 0 <= i < per_block or not 0 <= block_seed < max(self.keys, MAX_BLOCK_SEED + 1):
            raise IndexError(f"seed {i} of block {block_seed} is outside the {self.name} range "
                             f"({per_block} per seed, seeds 0–{max(self.keys, MAX_BLOCK_SEED + 1) - 1})")
        return self.start + (block_seed * self.stride if self.stride else 0) + i

    @property
    def end(self) -> int:
        return self.start + self.size

    def __contains__(self, seed: int) -> bool:
        return self.start <= seed < self.end


_BLOCKS = MAX_BLOCK_SEED + 1
SEEDS: dict[str, SeedRange] = {r.name: r for r in (
    SeedRange("evaluation", "evaluate", 50_000, 10_000, what="the verdict's episodes: baseline, candidate, every arm"),
    SeedRange("regression", "evaluate", 60_000, 10_000, what="Stage B: stress and every other slice"),
    SeedRange("validation", "select", 70_000, 10_000, what="checkpoint selection"),
    SeedRange("shadow", "select", 80_000, 10_000, what="Stage C: the baseline acts, the candidate proposes"),
    SeedRange("tuning", "fit", 90_000, 5_000, what="CMA-ES rollouts on the failure slice"),
    SeedRange("tuning-stability", "fit", 95_000, 5_000, what="CMA-ES stability rollouts on the nominal bins"),
    SeedRange("probe", "fit", 100_000, 10_000, what="the touch probe's validation runs"),
    SeedRange("competence", "fit", 110_000, 10_000, what="the arms' competence checks (reproduce the source)"),
    SeedRange("cell-check", "check", 120_000, 10_000, what="`hil cell check`'s success table"),
    SeedRange("corrections", "fit", 130_000, 10_000, what="the person watching the baseline for the cheaper arms' corrections"),
    SeedRange("act-demos", "fit", 140_000, 10_000, what="the shipped ACT checkpoint's demos (budgets/cards/act/)"),
    SeedRange("training", "fit", 1_000_000, 1_000 * _BLOCKS, 1_000, "each actor's first training episode"),
    SeedRange("demos", "fit", 2_000_000, 10_000 * _BLOCKS, 10_000, "demo recording attempts"),
    # keyed by the collection's own seed (training frames and the challenge set's, 0–9 999)
    SeedRange("reward-frames", "fit", 20_000_000, 100_000 * 10_000, 100_000,
              "the reward classifier's frame collection (slice × 10 000 + episode)"),
)}


def seed_range(name: str) -> SeedRange:
    try:
        return SEEDS[name]
    except KeyError:
        raise KeyError(f"no seed range {name!r} (known: {', '.join(SEEDS)})") from None


def uses(use: str) -> list[SeedRange]:
    return [r for r in SEEDS.values() if r.use == use]


def overlapping() -> list[tuple[str, str]]:
    """Pairs of ranges that share a seed (empty: the registry is sound)."""
    rs = list(SEEDS.values())
    return [(a.name, b.name) for i, a in enumerate(rs) for b in rs[i + 1:] if a.start < b.end and b.start < a.end]
