"""Write models/shading.onnx and models/fit.onnx: the same as ``lightfit export-onnx``.

python export/export_onnx.py [--out models] [--lights 4] [--iterations 20] [--opset 17]
"""

import sys

from lightfit_torch.cli import main

if __name__ == "__main__":
    sys.exit(main(["export-onnx", *sys.argv[1:]]))
