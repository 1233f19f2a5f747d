"""Decode Foxglove's protobuf messages the way a Foxglove client does: with the
FileDescriptorSet that the channel's schema carries (in an MCAP file or a server's advertise)."""

from functools import lru_cache

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory


@lru_cache(maxsize=64)
def message_class(name: str, descriptor_set: bytes):
    fds = descriptor_pb2.FileDescriptorSet.FromString(descriptor_set)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def decode(name: str, descriptor_set: bytes, data: bytes):
    """The message ``name`` in ``data``, by the schema ``descriptor_set``."""
    return message_class(name, bytes(descriptor_set)).FromString(bytes(data))
