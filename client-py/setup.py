"""Generates the gRPC stubs (hcg/v1/sim_pb2*.py) from the repository's proto/ at build time,
so the contract has one source of truth. Everything else is in pyproject.toml."""

import os
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent


def generate_stubs() -> None:
    from grpc_tools import protoc  # a build requirement (pyproject.toml)

    proto_root = Path(os.environ.get("HCG_PROTO_DIR", HERE.parent / "proto")).resolve()
    proto = proto_root / "hcg" / "v1" / "sim.proto"
    if not proto.is_file():
        raise SystemExit(f"hcg: {proto} not found; set HCG_PROTO_DIR to the repository's proto/")
    include = Path(protoc.__file__).parent / "_proto"
    args = [
        "grpc_tools.protoc",
        f"-I{proto_root}",
        f"-I{include}",
        f"--python_out={HERE}",
        f"--pyi_out={HERE}",
        f"--grpc_python_out={HERE}",
        str(proto),
    ]
    if protoc.main(args) != 0:
        raise SystemExit(f"hcg: protoc failed on {proto}")


class BuildPyWithStubs(build_py):
    def run(self):
        generate_stubs()
        super().run()


setup(cmdclass={"build_py": BuildPyWithStubs})
