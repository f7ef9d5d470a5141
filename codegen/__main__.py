"""Regenerate the committed model kernels: ``python -m codegen [--out DIR] [NAME ...]``."""
import argparse
from pathlib import Path

from codegen.generate import load_spec, write_model
from codegen.specs import SPECS

DEFAULT_OUT = Path(__file__).resolve().parent.parent / "rti_qih" / "models"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m codegen", description=__doc__)
    parser.add_argument("names", nargs="*", default=list(SPECS), help=f"models (default: {', '.join(SPECS)})")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder (default: rti_qih/models)")
    args = parser.parse_args(argv)
    for name in args.names:
        if name not in SPECS:
            parser.error(f"unknown model {name!r}; expected one of {', '.join(SPECS)}")
        spec, spec_path = load_spec(name)
        print(write_model(spec, spec_path, args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
