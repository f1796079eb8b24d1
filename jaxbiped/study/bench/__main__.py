"""A benchmark worker process: ``python -m jaxbiped.study.bench --worker KIND SPEC`` (``harness.Worker`` starts
it; ``harness.worker_main`` answers its requests). The benchmark itself runs as ``jaxbiped bench``."""
import sys

from jaxbiped.study.bench.harness import worker_main

if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--worker":
        worker_main(sys.argv[2], sys.argv[3])
    else:
        print("usage: jaxbiped bench [--json PATH] [--quick] (this module's --worker mode is internal)",
              file=sys.stderr)
        sys.exit(2)
