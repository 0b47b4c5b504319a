"""Regenerate the committed Python protocol modules from ``fedvru/v1/*.proto``.

protoc names generated imports after the .proto package path (``fedvru.v1``); the modules
live flat in ``fedvru.proto``, so the imports are rewritten. Run with
``python -m fedvru.proto.codegen`` (needs the ``dev`` extra for grpcio-tools).
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
from pathlib import Path

PROTO_ROOT = Path(__file__).resolve().parent
PROTO_FILES = sorted((PROTO_ROOT / "fedvru" / "v1").glob("*.proto"))
_GENERATED_IMPORT = re.compile(r"^from fedvru\.v1 import ", re.MULTILINE)


def generate(out_dir: Path) -> list[Path]:
    """Write the generated modules into ``out_dir`` and return their paths."""
    from grpc_tools import protoc
    import grpc_tools

    include = Path(grpc_tools.__file__).parent / "_proto"
    with tempfile.TemporaryDirectory() as raw_dir:
        args = [
            "protoc",
            f"-I{PROTO_ROOT}",
            f"-I{include}",
            f"--python_out={raw_dir}",
            f"--pyi_out={raw_dir}",
            f"--grpc_python_out={raw_dir}",
            *(str(p.relative_to(PROTO_ROOT)) for p in PROTO_FILES),
        ]
        if protoc.main(args) != 0:
            raise RuntimeError("protoc failed on " + ", ".join(p.name for p in PROTO_FILES))
        written = []
        for generated in sorted((Path(raw_dir) / "fedvru" / "v1").iterdir()):
            text = _GENERATED_IMPORT.sub("from fedvru.proto import ", generated.read_text())
            target = out_dir / generated.name
            target.write_text(text)
            written.append(target)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=PROTO_ROOT, help="target folder (default: the package)")
    args = parser.parse_args(argv)
    for path in generate(args.out):
        sys.stdout.write(f"wrote {path}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
