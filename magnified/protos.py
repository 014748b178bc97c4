"""Build protobuf message classes at run time from the project's .proto files (no system protoc)."""
from __future__ import annotations

import functools
import os
import tempfile
from pathlib import Path

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory


@functools.lru_cache(maxsize=None)
def load_messages(proto_path: str | os.PathLike) -> dict[str, type]:
    """Compile `proto_path` with grpcio-tools' bundled protoc and return {full_name: message class}.

    The descriptors go into a private pool, so two files may reuse a package name without clashing
    with the default pool (or with tensorflow's own WOMD classes, if a user has them).
    """
    from grpc_tools import protoc  # grpcio-tools ships protoc as a Python module

    proto_path = Path(proto_path).resolve()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "set.pb"
        args = ["protoc", f"-I{proto_path.parent}", f"--descriptor_set_out={out}", "--include_imports",
                proto_path.name]
        if protoc.main(args) != 0:
            raise RuntimeError(f"protoc failed to compile {proto_path}")
        fds = descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes())
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    files = [pool.FindFileByName(fd.name) for fd in fds.file]
    classes = message_factory.GetMessageClassesForFiles([f.name for f in files], pool)
    return dict(classes)
