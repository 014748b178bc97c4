"""Build protobuf message classes at run time from the project's .proto files (no system protoc)."""
from __future__ import annotations

import functools
import os
import tempfile
from pathlib import Path

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory


def compile_protos(root: str | os.PathLike, names: tuple[str, ...]) -> dict[str, type]:
    """Compile `names` (paths relative to `root`) with grpcio-tools' bundled protoc, protobuf's
    well-known types on the include path, and return {full_name: message class}.

    The descriptors go into a private pool, so two files may reuse a package name without clashing
    with the default pool (or with tensorflow's own WOMD classes, if a user has them).
    """
    from grpc_tools import protoc  # grpcio-tools ships protoc as a Python module

    root = Path(root).resolve()
    well_known = Path(protoc.__file__).resolve().parent / "_proto"
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "set.pb"
        args = ["protoc", f"-I{root}", f"-I{well_known}", f"--descriptor_set_out={out}", "--include_imports",
                *names]
        if protoc.main(args) != 0:
            raise RuntimeError(f"protoc failed to compile {', '.join(names)} under {root}")
        fds = descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes())
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return dict(message_factory.GetMessageClassesForFiles([fd.name for fd in fds.file], pool))


@functools.lru_cache(maxsize=None)
def load_messages(proto_path: str | os.PathLike) -> dict[str, type]:
    """{full_name: message class} of one .proto file (its imports resolved beside it)."""
    proto_path = Path(proto_path).resolve()
    return compile_protos(proto_path.parent, (proto_path.name,))
