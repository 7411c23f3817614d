"""Writes this crate's .proto files from the descriptors of the official packages.

The field names, numbers and types of dm_env_rpc v1 are the interface, so they are taken
from the descriptors that the official Python package (dm-env-rpc 1.1.7, Apache-2.0) and
googleapis-common-protos (google.rpc.Status, Apache-2.0) compile in, not copied from a file.
The text is written by this script; comments in the upstream files are not reproduced.

Run from the repository root, after `pip install dm-env-rpc==1.1.7 'grpcio>=1.70' 'protobuf>=5.29'`:

    python rust/server/proto/gen_proto.py

then regenerate the Rust code (`cargo test -p formation-server codegen -- --ignored`, see
tests/codegen.rs). `tests/test_server_descriptors.py` checks that the descriptors compiled from
the files written here equal the official ones, field for field.
"""

from __future__ import annotations

import os

from google.protobuf import descriptor_pb2 as d

HERE = os.path.dirname(os.path.abspath(__file__))

HEADER = """\
// Written by gen_proto.py from the descriptors of the official packages: do not edit.
// Interface: {what} ({licence}). Field names, numbers and types are the
// interface's; the text is this project's.
"""

SCALARS = {
    d.FieldDescriptorProto.TYPE_DOUBLE: "double",
    d.FieldDescriptorProto.TYPE_FLOAT: "float",
    d.FieldDescriptorProto.TYPE_INT64: "int64",
    d.FieldDescriptorProto.TYPE_UINT64: "uint64",
    d.FieldDescriptorProto.TYPE_INT32: "int32",
    d.FieldDescriptorProto.TYPE_FIXED64: "fixed64",
    d.FieldDescriptorProto.TYPE_FIXED32: "fixed32",
    d.FieldDescriptorProto.TYPE_BOOL: "bool",
    d.FieldDescriptorProto.TYPE_STRING: "string",
    d.FieldDescriptorProto.TYPE_BYTES: "bytes",
    d.FieldDescriptorProto.TYPE_UINT32: "uint32",
    d.FieldDescriptorProto.TYPE_SFIXED32: "sfixed32",
    d.FieldDescriptorProto.TYPE_SFIXED64: "sfixed64",
    d.FieldDescriptorProto.TYPE_SINT32: "sint32",
    d.FieldDescriptorProto.TYPE_SINT64: "sint64",
}


def type_name(f: d.FieldDescriptorProto) -> str:
    if f.type in SCALARS:
        return SCALARS[f.type]
    return f.type_name  # fully qualified (leading dot): unambiguous in any package


def field_line(f: d.FieldDescriptorProto, maps: dict[str, d.DescriptorProto]) -> str:
    opts = []
    if f.options.HasField("packed"):
        opts.append(f"packed = {str(f.options.packed).lower()}")
    if f.options.deprecated:
        opts.append("deprecated = true")
    tail = f" [{', '.join(opts)}]" if opts else ""
    if f.type == d.FieldDescriptorProto.TYPE_MESSAGE and f.type_name in maps:
        entry = maps[f.type_name]
        k, v = entry.field
        return f"map<{type_name(k)}, {type_name(v)}> {f.name} = {f.number}{tail};"
    label = "repeated " if f.label == d.FieldDescriptorProto.LABEL_REPEATED else ""
    if f.proto3_optional:
        label = "optional "
    return f"{label}{type_name(f)} {f.name} = {f.number}{tail};"


def reserved(m, ind: str) -> list[str]:
    out = []
    if m.reserved_range:
        parts = [str(r.start) if r.end == r.start + 1 else f"{r.start} to {r.end - 1}" for r in m.reserved_range]
        out.append(f"{ind}reserved {', '.join(parts)};")
    if m.reserved_name:
        out.append(f"{ind}reserved {', '.join(repr(n) for n in m.reserved_name)};")
    return out


def enum(e: d.EnumDescriptorProto, ind: str) -> list[str]:
    out = [f"{ind}enum {e.name} {{"]
    out += [f"{ind}  {v.name} = {v.number};" for v in e.value]
    out += reserved(e, ind + "  ")
    out.append(f"{ind}}}")
    return out


def message(m: d.DescriptorProto, scope: str, ind: str) -> list[str]:
    full = f"{scope}.{m.name}"
    maps = {f"{full}.{n.name}": n for n in m.nested_type if n.options.map_entry}
    out = [f"{ind}message {m.name} {{"]
    for n in m.nested_type:
        if not n.options.map_entry:
            out += message(n, full, ind + "  ")
    for e in m.enum_type:
        out += enum(e, ind + "  ")
    done_oneofs = set()
    for f in m.field:
        if f.HasField("oneof_index") and not f.proto3_optional:
            i = f.oneof_index
            if i in done_oneofs:
                continue
            done_oneofs.add(i)
            out.append(f"{ind}  oneof {m.oneof_decl[i].name} {{")
            for g in m.field:
                if g.HasField("oneof_index") and g.oneof_index == i:
                    out.append(f"{ind}    {field_line(g, maps)}")
            out.append(f"{ind}  }}")
        else:
            out.append(f"{ind}  {field_line(f, maps)}")
    out += reserved(m, ind + "  ")
    out.append(f"{ind}}}")
    return out


def file_text(fd: d.FileDescriptorProto, what: str, licence: str) -> str:
    out = [HEADER.format(what=what, licence=licence), f'syntax = "{fd.syntax or "proto2"}";', ""]
    out.append(f"package {fd.package};")
    out.append("")
    for dep in fd.dependency:
        out.append(f'import "{dep}";')
    if fd.dependency:
        out.append("")
    opts = fd.options
    for field, value in opts.ListFields():
        v = f'"{value}"' if isinstance(value, str) else str(value).lower()
        out.append(f"option {field.name} = {v};")
    if opts.ListFields():
        out.append("")
    for e in fd.enum_type:
        out += enum(e, "")
        out.append("")
    for m in fd.message_type:
        out += message(m, "." + fd.package, "")
        out.append("")
    for s in fd.service:
        out.append(f"service {s.name} {{")
        for r in s.method:
            cs = "stream " if r.client_streaming else ""
            ss = "stream " if r.server_streaming else ""
            out.append(f"  rpc {r.name}({cs}{r.input_type}) returns ({ss}{r.output_type});")
        out.append("}")
        out.append("")
    return "\n".join(out).rstrip() + "\n"


def official() -> list[tuple[d.FileDescriptorProto, str, str]]:
    from dm_env_rpc.v1 import dm_env_rpc_pb2
    from dm_env_rpc.v1.extensions import properties_pb2
    from google.rpc import status_pb2

    out = []
    for mod, what, lic in [
        (status_pb2, "google.rpc.Status of googleapis", "Apache-2.0, Google LLC"),
        (dm_env_rpc_pb2, "dm_env_rpc v1", "Apache-2.0, DeepMind Technologies Limited"),
        (properties_pb2, "dm_env_rpc v1 properties extension", "Apache-2.0, DeepMind Technologies Limited"),
    ]:
        fd = d.FileDescriptorProto()
        mod.DESCRIPTOR.CopyToProto(fd)
        out.append((fd, what, lic))
    return out


def main() -> None:
    for fd, what, lic in official():
        path = os.path.join(HERE, fd.name)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "w", encoding="utf-8") as f:
            f.write(file_text(fd, what, lic))
        print("wrote", os.path.relpath(path))


if __name__ == "__main__":
    main()
