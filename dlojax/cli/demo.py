"""``dlojax demo``: the whole job on built-in data, beside naive sorting."""

from __future__ import annotations

from dlojax.cli.common import PROG

def cmd_demo(args) -> int:
    from dlojax import demo

    return int(demo.run(out=args.out, frames=args.frames, seed=args.seed) or 0)


_DEMO_EXAMPLE = f"""\
example:
  {PROG} demo                 # prints a table, writes dlojax_demo.png if matplotlib is there
  {PROG} demo --out demo.png --frames 100"""


def add_parser(sub, **kw) -> None:
    de = sub.add_parser(
        "demo", help="the whole job on built-in synthetic data, beside the naive baseline",
        description="Simulates a moving cable with hidden markers and an outlier, estimates "
        "its shape and prints the paper's measures beside naive nearest-neighbour sorting.",
        epilog=_DEMO_EXAMPLE, **kw,
    )
    de.add_argument("--out", default="dlojax_demo.png", help="PNG to write (dlojax_demo.png)")
    de.add_argument("--frames", type=int, default=200, help="frames to simulate (200)")
    de.add_argument("--seed", type=int, default=0)
    de.set_defaults(func=cmd_demo)
