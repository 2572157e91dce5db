"""The mock CX5130's OPC-UA side, in the style of a TwinCAT TF6100 server.

Owns the OPC-UA address space of the mock PLC and its refresh from PLC
memory. Every served symbol appears as ``ns=<idx>;s=<symbol path>`` (for
example ``GVL_CDPR.nSampleCount``) where ``<idx>`` is the index of the
namespace URI ``NAMESPACE_URI`` (clients look it up by URI). Like TF6100:

* a GVL is a folder under ``Objects/PLC1``;
* a struct is an object node whose members are child variables
  (``GVL_CDPR.stGateway.nHeartbeat``);
* an array of elementary values is one array variable
  (``GVL_CDPR.aTorqueBuffer[7].afTorque`` is Float[4]); an array of structs
  is an object with one child object per element (``GVL_CDPR.aTorqueBuffer[7]``).

REAL is a Float variant, LREAL Double, BOOL Boolean, UINT UInt16, INT and
enums Int16, UDINT UInt32, ULINT UInt64. Every node is read-only (the
gateway writes over ADS, in one write, as docs/INTERFACES.md asks).

Values are refreshed from PLC memory every ``refresh_s`` (20 ms) in the
server's own thread: one short copy under the cycle lock, then only the
leaves whose bytes changed are written into the address space, so the PLC
cycle never waits on OPC-UA.
"""

from __future__ import annotations

import asyncio
import logging
import struct
import threading
from collections.abc import Sequence
from dataclasses import dataclass

from asyncua import Server, ua

from gateway.opcua import uatypes
from plc_mock.ads_server import PlcMemory

__all__ = ["NAMESPACE_URI", "MockOpcUaServer", "UaLeaf", "UaObject", "nodes_from_memory"]

NAMESPACE_URI = "urn:BeckhoffAutomation:Ua:PLC1"

_VARIANTS = {
    "?": ua.VariantType.Boolean,
    "B": ua.VariantType.Byte,
    "b": ua.VariantType.SByte,
    "H": ua.VariantType.UInt16,
    "h": ua.VariantType.Int16,
    "I": ua.VariantType.UInt32,
    "i": ua.VariantType.Int32,
    "Q": ua.VariantType.UInt64,
    "q": ua.VariantType.Int64,
    "f": ua.VariantType.Float,
    "d": ua.VariantType.Double,
}



@dataclass(frozen=True)
class UaObject:
    """A folder or struct node: ``path`` is its node id string, ``parent`` its parent's."""

    path: str
    browse_name: str
    parent: str | None  # None: directly under Objects/PLC1


@dataclass(frozen=True)
class UaLeaf:
    """A variable node holding ``count`` values of struct code ``code`` at a byte range."""

    path: str
    browse_name: str
    parent: str
    storage: str  # top-level symbol in PLC memory
    start: int  # byte offset inside it
    code: str  # one struct format character: "?", "H", "h", "I", "Q", "f", ...
    count: int = 1  # > 1: an array variable

    @property
    def size(self) -> int:
        return struct.calcsize("<" + self.code) * self.count

    def decode(self, data: bytes) -> object:
        values = struct.unpack_from(f"<{self.count}{self.code}", data, self.start)
        return list(values) if self.count > 1 else values[0]

    @property
    def variant_type(self) -> ua.VariantType:
        return _VARIANTS[self.code]


class MockOpcUaServer:
    """asyncua server in its own thread, serving ``leaves`` from ``memory``.

    ``start()`` returns once the endpoint listens (raises ``OSError`` when
    it cannot bind); ``stop()`` shuts it down and joins the thread.
    """

    def __init__(self, endpoint: str, objects: Sequence[UaObject], leaves: Sequence[UaLeaf],
                 memory: PlcMemory, lock: threading.RLock, refresh_s: float = 0.02) -> None:
        self.endpoint = endpoint
        self.objects = list(objects)
        self.leaves = list(leaves)
        self.memory = memory
        self.lock = lock
        self.refresh_s = refresh_s
        self.namespace_index: int | None = None
        self._storages = sorted({leaf.storage for leaf in self.leaves})
        self._thread = threading.Thread(target=self._thread_main, name="opcua-server", daemon=True)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopping: asyncio.Event | None = None
        self._started = threading.Event()
        self._error: BaseException | None = None

    def start(self, timeout_s: float = 30.0) -> None:
        self._thread.start()
        if not self._started.wait(timeout_s):
            raise TimeoutError(f"OPC-UA server at {self.endpoint} did not start in {timeout_s} s")
        if self._error is not None:
            raise self._error

    def stop(self, timeout_s: float = 5.0) -> None:
        if self._loop is not None and self._stopping is not None:
            self._loop.call_soon_threadsafe(self._stopping.set)
        self._thread.join(timeout_s)

    def _thread_main(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as error:  # reported to start(); never silently lost
            self._error = error
            self._started.set()

    def _snapshot(self) -> dict[str, bytes]:
        with self.lock:
            return {name: self.memory.read_bytes(name) for name in self._storages}

    async def _serve(self) -> None:
        logging.getLogger("asyncua").setLevel(logging.ERROR)
        self._loop = asyncio.get_running_loop()
        self._stopping = asyncio.Event()
        server = Server()
        await server.init()
        server.set_endpoint(self.endpoint)
        server.set_server_name("cdpr-plc-mock (TF6100 style)")
        server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        index = await server.register_namespace(NAMESPACE_URI)
        self.namespace_index = index
        snapshot = self._snapshot()
        # One bulk AddNodes call: node by node, 2000 nodes take seconds.
        items = [_object_item(uatypes.node_id("PLC1", index), ua.QualifiedName("PLC1", index),
                              server.nodes.objects.nodeid, folder=True)]
        root = items[0].RequestedNewNodeId
        for obj in self.objects:
            parent = root if obj.parent is None else uatypes.node_id(obj.parent, index)
            items.append(_object_item(uatypes.node_id(obj.path, index),
                                      ua.QualifiedName(obj.browse_name, index), parent,
                                      folder=obj.parent is None))
        node_ids = []
        for leaf in self.leaves:
            node_id = uatypes.node_id(leaf.path, index)
            value = ua.Variant(leaf.decode(snapshot[leaf.storage]), leaf.variant_type)
            items.append(_variable_item(node_id, ua.QualifiedName(leaf.browse_name, index),
                                        uatypes.node_id(leaf.parent, index), value, leaf))
            node_ids.append(node_id)
        for result in await server.iserver.isession.add_nodes(items):
            result.StatusCode.check()
        await server.start()
        try:
            self._started.set()
            await self._refresh(server, node_ids, snapshot)
        finally:
            # Close the endpoint and its sessions only: the internal server's
            # full stop waits up to 1 s for its clock task, which asyncio.run
            # cancels anyway when this coroutine returns.
            assert server.bserver is not None  # set by server.start()
            await server.bserver.stop()

    async def _refresh(self, server: Server, node_ids: list[ua.NodeId],
                       previous: dict[str, bytes]) -> None:
        assert self._stopping is not None
        by_storage: dict[str, list[tuple[UaLeaf, ua.NodeId]]] = {}
        for leaf, node_id in zip(self.leaves, node_ids, strict=True):
            by_storage.setdefault(leaf.storage, []).append((leaf, node_id))
        while not self._stopping.is_set():
            try:
                await asyncio.wait_for(self._stopping.wait(), self.refresh_s)
                return
            except TimeoutError:
                pass
            current = self._snapshot()  # one short hold of the cycle lock
            # Symbols are written in declaration order, and docs/INTERFACES.md declares
            # aTorqueBuffer before nSampleCount: a client never sees a count newer
            # than the ring slots it then reads (the same rule as the sampler's).
            for storage, members in by_storage.items():
                new, old = current[storage], previous[storage]
                if new == old:
                    continue
                for leaf, node_id in members:
                    end = leaf.start + leaf.size
                    if new[leaf.start:end] != old[leaf.start:end]:
                        value = ua.DataValue(ua.Variant(leaf.decode(new), leaf.variant_type))
                        await server.write_attribute_value(node_id, value)
            previous = current


_DATA_TYPES = {
    ua.VariantType.Boolean: ua.ObjectIds.Boolean, ua.VariantType.Byte: ua.ObjectIds.Byte,
    ua.VariantType.SByte: ua.ObjectIds.SByte, ua.VariantType.UInt16: ua.ObjectIds.UInt16,
    ua.VariantType.Int16: ua.ObjectIds.Int16, ua.VariantType.UInt32: ua.ObjectIds.UInt32,
    ua.VariantType.Int32: ua.ObjectIds.Int32, ua.VariantType.UInt64: ua.ObjectIds.UInt64,
    ua.VariantType.Int64: ua.ObjectIds.Int64, ua.VariantType.Float: ua.ObjectIds.Float,
    ua.VariantType.Double: ua.ObjectIds.Double,
}


def _object_item(node_id: ua.NodeId, name: ua.QualifiedName, parent: ua.NodeId, *,
                 folder: bool) -> ua.AddNodesItem:
    item = ua.AddNodesItem()
    item.RequestedNewNodeId = node_id
    item.BrowseName = name
    item.NodeClass = ua.NodeClass.Object
    item.ParentNodeId = parent
    item.ReferenceTypeId = uatypes.node_id(ua.ObjectIds.Organizes if folder
                                     else ua.ObjectIds.HasComponent)
    item.TypeDefinition = uatypes.node_id(ua.ObjectIds.FolderType if folder
                                    else ua.ObjectIds.BaseObjectType)
    attributes = ua.ObjectAttributes()
    attributes.DisplayName = ua.LocalizedText(name.Name)
    attributes.Description = ua.LocalizedText(name.Name)
    item.NodeAttributes = attributes
    return item


def _variable_item(node_id: ua.NodeId, name: ua.QualifiedName, parent: ua.NodeId,
                   value: ua.Variant, leaf: UaLeaf) -> ua.AddNodesItem:
    item = ua.AddNodesItem()
    item.RequestedNewNodeId = node_id
    item.BrowseName = name
    item.NodeClass = ua.NodeClass.Variable
    item.ParentNodeId = parent
    item.ReferenceTypeId = uatypes.node_id(ua.ObjectIds.HasComponent)
    item.TypeDefinition = uatypes.node_id(ua.ObjectIds.BaseDataVariableType)
    attributes = ua.VariableAttributes()
    attributes.DisplayName = ua.LocalizedText(name.Name)
    attributes.Description = ua.LocalizedText(name.Name)
    attributes.DataType = uatypes.node_id(_DATA_TYPES[leaf.variant_type])
    attributes.Value = value
    if leaf.count > 1:
        attributes.ValueRank = ua.ValueRank.OneDimension
        attributes.ArrayDimensions = [leaf.count]
    else:
        attributes.ValueRank = ua.ValueRank.Scalar
    attributes.AccessLevel = ua.AccessLevel.CurrentRead.mask
    attributes.UserAccessLevel = ua.AccessLevel.CurrentRead.mask
    attributes.WriteMask = 0
    attributes.UserWriteMask = 0
    item.NodeAttributes = attributes
    return item


_CODE_OF_ADS_TYPE = {33: "?", 17: "B", 16: "b", 18: "H", 2: "h", 19: "I", 3: "i",
                     21: "Q", 20: "q", 4: "f", 5: "d"}
_ADST_BIGTYPE = 65


def nodes_from_memory(memory: PlcMemory, gvls: Sequence[str] | None = None,
                      ) -> tuple[list[UaObject], list[UaLeaf]]:
    """The TF6100-style node tree of the executor's symbols (all GVLs, or ``gvls``).

    Symbols of a type the mock cannot show (strings) are left out.
    """
    wanted = None if gvls is None else {g.lower() for g in gvls}
    objects: list[UaObject] = []
    leaves: list[UaLeaf] = []
    seen_gvls: set[str] = set()
    for info in memory.symbols.values():
        gvl = info.name.split(".", 1)[0]
        if info.name.count(".") != 1 or (wanted is not None and gvl.lower() not in wanted):
            continue
        if gvl not in seen_gvls:
            seen_gvls.add(gvl)
            objects.append(UaObject(gvl, gvl, None))
        _add_nodes(memory, info, info, gvl, objects, leaves)
    return objects, leaves


def _add_nodes(memory, info, top, parent: str, objects: list[UaObject],
               leaves: list[UaLeaf]) -> None:
    browse_name = info.name[len(parent) + 1:] if info.name.startswith(parent + ".") else (
        info.name.rsplit(".", 1)[-1])
    start = info.index_offset - top.index_offset
    bounds = getattr(info, "array_bounds", None)
    if bounds is not None:
        lo, hi = bounds
        code = _CODE_OF_ADS_TYPE.get(info.ads_type)
        if info.ads_type != _ADST_BIGTYPE and code is not None:
            leaves.append(UaLeaf(info.name, browse_name, parent, top.name, start, code,
                                 hi - lo + 1))
            return
        objects.append(UaObject(info.name, browse_name, parent))
        for index in range(lo, hi + 1):
            _add_nodes(memory, memory.resolve(f"{info.name}[{index}]"), top, info.name,
                       objects, leaves)
        return
    fields = getattr(info, "fields", ())
    if fields:
        objects.append(UaObject(info.name, browse_name, parent))
        for member in fields:
            _add_nodes(memory, memory.resolve(f"{info.name}.{member}"), top, info.name,
                       objects, leaves)
        return
    code = _CODE_OF_ADS_TYPE.get(info.ads_type)
    if code is not None:
        leaves.append(UaLeaf(info.name, browse_name, parent, top.name, start, code))
