"""Write generated kernel modules: ``python -m codegen [--out DIR] [NAME | SPEC.py ...]``.

A NAME is a shipped model (``codegen/specs/NAME.py``, default folder ``rti_qih/models``: this
regenerates the committed modules); a SPEC.py is any file defining ``spec() -> ModelSpec``
(default folder: the current one).  No argument regenerates every shipped model.  The module is
``DIR/<spec.name>_kernels.py``; ``rti_qih.Model.from_spec`` does the same into a cache folder.
"""
import argparse
from pathlib import Path

from codegen.generate import load_spec, write_model
from codegen.kernel_cache import load_spec_file
from codegen.specs import SPECS

PACKAGE_MODELS = Path(__file__).resolve().parent.parent / "rti_qih" / "models"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m codegen", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("models", nargs="*", metavar="NAME|SPEC.py",
                        help=f"shipped models ({', '.join(SPECS)}) or spec files (default: every shipped model)")
    parser.add_argument("--out", type=Path, default=None,
                        help="output folder (default: rti_qih/models for shipped names, the current folder for spec files)")
    args = parser.parse_args(argv)
    for item in args.models or list(SPECS):
        if item.endswith(".py") or Path(item).is_file():
            try:
                spec = load_spec_file(item)
            except (ValueError, TypeError) as exc:
                parser.error(str(exc))
            header, default_out = Path(item).name, Path.cwd()
        elif item in SPECS:
            spec, header = load_spec(item)
            default_out = PACKAGE_MODELS
        else:
            parser.error(f"{item!r}: expected a shipped model ({', '.join(SPECS)}) or a .py spec file")
        print(write_model(spec, header, args.out if args.out is not None else default_out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
