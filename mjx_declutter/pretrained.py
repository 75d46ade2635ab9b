"""Policies that ship with the package, to watch and re-measure without training (issue 31, item 6).

Each one is a folder ``assets/policies/<name>/``: ``policy/<epoch>`` (the actor and its normalisers alone, the
layout `checkpoint.load_checkpoint` reads on any machine, 0.6 MB) and ``card.json``, a `Card`: what it is, the
commands that trained it, the card and software it trained on, and what it measured.

    python -m mjx_declutter.play --pretrained declutter-camera --side-by-side   # -> play-declutter-camera.mp4
    python experiments/objects_revealed.py --pretrained declutter-camera       # -> objects_revealed-declutter-camera

A run of your own becomes one with ``play --checkpoint RUN --epoch E --export-policy assets/policies/NAME``
and a card.json beside it.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).parent / "assets" / "policies"
CARD = "card.json"


@dataclasses.dataclass(frozen=True)
class Card:
    """card.json of a shipped policy; every field is required, so a card cannot leave one out."""
    summary: str    # one line: what the policy does and how well
    epoch: int      # the epoch under policy/ that is the policy
    task: str       # the env it acts in (EnvConfig.task); play and objects_revealed rebuild it from the checkpoint
    trained_on: str  # the card and software it trained on
    recipe: list    # the commands that trained it, in order
    figures: dict   # what it measured: name -> value or "value [95% CI]", each with its command in `recipe`
    results: str    # where the figures are written up (a file of this repository)


class Pretrained(NamedTuple):
    """A shipped policy: its name, the folder to pass as a checkpoint logdir, and its card."""
    name: str
    logdir: str
    card: Card


def _read(folder: Path) -> Pretrained:
    path = folder / CARD
    try:
        raw = json.loads(path.read_text())
        card = Card(**raw)
    except (OSError, ValueError, TypeError) as e:  # a broken card is the package's bug: name the file
        raise ValueError(f"shipped policy {folder.name}: {path} is not a valid card ({type(e).__name__}: {e})") \
            from None
    if not (folder / "policy" / str(card.epoch)).is_dir():
        raise ValueError(f"shipped policy {folder.name}: its card names epoch {card.epoch}, which "
                         f"{folder / 'policy'} does not hold")
    return Pretrained(folder.name, str(folder), card)


def names(root: Path | None = None) -> list[str]:
    """The shipped policies' names, sorted (folders of ``root`` with a card.json)."""
    root = Path(root or ROOT)
    return sorted(d.name for d in root.iterdir() if (d / CARD).is_file()) if root.is_dir() else []


def get(name: str, root: Path | None = None) -> Pretrained:
    """The shipped policy ``name``; ValueError naming those there are if there is none of that name."""
    known = names(root)
    if name not in known:
        raise ValueError(f"--pretrained {name!r}: no such policy; shipped: {', '.join(known) or 'none'}")
    return _read(Path(root or ROOT) / name)


def add_flag(parser) -> None:
    """--pretrained NAME on a command that also takes --checkpoint DIR and --epoch (checkpoint_of reads it)."""
    parser.add_argument("--pretrained", metavar="NAME", default=None,
                        help="a policy shipped in the package, instead of --checkpoint (at the epoch its card "
                             f"names; mjx_declutter/pretrained.py): {', '.join(names()) or 'none shipped'}")


def checkpoint_of(args) -> Pretrained | None:
    """For a command with --checkpoint/--epoch and --pretrained: sets args.checkpoint and args.epoch from the
    shipped policy (its card's epoch), and returns it; None without --pretrained. ValueError for both flags."""
    if args.pretrained is None:
        return None
    if args.checkpoint:
        raise ValueError("pass --checkpoint DIR or --pretrained NAME, not both")
    if args.epoch is not None:
        raise ValueError("--pretrained takes the epoch its card names; --epoch is for --checkpoint")
    p = get(args.pretrained)
    args.checkpoint, args.epoch = p.logdir, p.card.epoch
    return p
