"""The project's dm_env_rpc .proto files declare exactly the official interface.

`rust/server/proto/descriptor_set.bin` is what protox compiles from the project's .proto files
(kept fresh by the Rust test `rust/server/tests/codegen.rs`); here it is compared, message by
message and field by field, with the descriptors compiled into the official Python packages.
"""

from __future__ import annotations

import pathlib

import pytest

descriptor_pb2 = pytest.importorskip("google.protobuf.descriptor_pb2")
dm_env_rpc_pb2 = pytest.importorskip("dm_env_rpc.v1.dm_env_rpc_pb2")
properties_pb2 = pytest.importorskip("dm_env_rpc.v1.extensions.properties_pb2")
status_pb2 = pytest.importorskip("google.rpc.status_pb2")

SET = pathlib.Path(__file__).resolve().parents[1] / "rust" / "server" / "proto" / "descriptor_set.bin"


def _repeated(field) -> bool:
    # protobuf >= 6 has `is_repeated`; older versions only `label`.
    if hasattr(field, "is_repeated"):
        return field.is_repeated
    return field.label == field.LABEL_REPEATED


def _normalise(msg) -> None:
    """Drops what is not interface: source locations, derived JSON names, empty option sets."""
    for field, value in list(msg.ListFields()):
        if field.name in ("source_code_info", "json_name"):
            msg.ClearField(field.name)
        elif field.type == field.TYPE_MESSAGE:
            items = value if _repeated(field) else [value]
            for item in items:
                _normalise(item)
            if not _repeated(field) and value.ByteSize() == 0 and field.name == "options":
                msg.ClearField(field.name)


def _ours() -> dict[str, descriptor_pb2.FileDescriptorProto]:
    fds = descriptor_pb2.FileDescriptorSet.FromString(SET.read_bytes())
    return {f.name: f for f in fds.file}


def _official(module) -> descriptor_pb2.FileDescriptorProto:
    fd = descriptor_pb2.FileDescriptorProto()
    module.DESCRIPTOR.CopyToProto(fd)
    return fd


def _fields(fd):
    """(message path, field name) -> field, over all nested messages."""
    out = {}

    def walk(msgs, scope):
        for m in msgs:
            path = f"{scope}.{m.name}"
            for f in m.field:
                out[(path, f.name)] = f
            walk(m.nested_type, path)

    walk(fd.message_type, fd.package)
    return out


@pytest.mark.parametrize("module", [dm_env_rpc_pb2, properties_pb2, status_pb2], ids=lambda m: m.__name__)
def test_project_descriptor_equals_official(module):
    official = _official(module)
    ours = _ours().get(official.name)
    assert ours is not None, f"{official.name} missing from {SET}"
    _normalise(official)
    _normalise(ours)
    a, b = _fields(official), _fields(ours)
    assert sorted(a) == sorted(b), (
        f"fields differ: only official {sorted(set(a) - set(b))}, only ours {sorted(set(b) - set(a))}"
    )
    for key, f in a.items():
        assert b[key] == f, f"{key}: official {f} != ours {b[key]}"
    # Everything else too: enums, services, oneofs, reserved ranges, map entries, options, order.
    assert ours == official


def test_descriptor_set_has_only_the_declared_files():
    assert sorted(_ours()) == sorted(
        [
            "google/protobuf/any.proto",
            "google/rpc/status.proto",
            "dm_env_rpc/v1/dm_env_rpc.proto",
            "dm_env_rpc/v1/extensions/properties.proto",
        ]
    )
