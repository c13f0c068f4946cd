"""The main job: the paper's benchmark with the learned decoder and the analytic silhouette model.

    python experiments/compare_models.py            # full benchmark, both built-in models
    python experiments/compare_models.py --quick    # 4 cores x 2 tests: about 3 min on 2 cores
    python experiments/compare_models.py --help     # every option

Both models run perception and action on the same trials; the side-by-side table is printed and
the results directory (config, trials, per-trial CSV, summary JSON/Markdown, plots) is written.
Same as `pixelai benchmark`.
"""

import argparse
import sys

from pixelai.benchmark.cli import add_arguments, run_from_args


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(ap)
    return run_from_args(ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
