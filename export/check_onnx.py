"""Run the ONNX parity suite and print its JSON report: the same as ``lightfit check-onnx``.

python export/check_onnx.py models/ [--panoramas DIR] [--threads 2]
"""

import sys

from lightfit_torch.cli import main

if __name__ == "__main__":
    sys.exit(main(["check-onnx", *sys.argv[1:]]))
