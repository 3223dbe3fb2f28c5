"""Soak benchmark (issue: reliability): `python benchmarks/soak.py [mixline bench soak options]`.

Same as `mixline bench soak`; see `mixline bench soak --help`. Exit status 1 when the bar fails."""
import sys

from mixline.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "soak", *sys.argv[1:]]))
