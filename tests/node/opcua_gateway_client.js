// An independent OPC-UA client (node-opcua) run against the gateway's flag server.
//
// Argument: one JSON object
//   endpoint, policy ("None" | "Basic256Sha256" | ...), mode ("None" | "Sign" | "SignAndEncrypt"),
//   certificate, privateKey (PEM files, secure channels), pki (folder of the client's trust store),
//   trustServer (DER file of the server certificate to trust, or null: trust nothing),
//   serverCertificate (DER file: skip endpoint discovery, open the channel as asked),
//   user, password (omitted: anonymous), robot, steps: [{op, ...}]
// Prints one JSON object on its last line:
//   {connected, error, error_text, connect_s, log (node-opcua's last log lines),
//    steps: [{op, ok, status, ...}]}
// A step's failure is a result (status = the OPC-UA status name), not a failed run.
"use strict";

const fs = require("fs");

// node-opcua logs what the server's ERR message said but does not put it into the
// connect error: keep its log lines for the result.
const logged = [];
for (const stream of [process.stdout, process.stderr]) {
  const write = stream.write.bind(stream);
  stream.write = (chunk, ...rest) => { logged.push(String(chunk)); return write(chunk, ...rest); };
}

// node-opcua-client's own dependency (hoisted), for the client's trust store.
const { OPCUACertificateManager } = require("node-opcua-certificate-manager");
const {
  OPCUAClient, MessageSecurityMode, SecurityPolicy, AttributeIds,
  UserTokenType, TimestampsToReturn, DataType, BrowseDirection, StatusCodes,
} = require("node-opcua-client");

const args = JSON.parse(process.argv[2]);

function statusName(error) {
  const text = String((error && error.message) || error);
  const match = text.match(/Bad[A-Za-z]+/);
  return match ? match[0] : text.split("\n")[0];
}

async function main() {
  const result = { connected: false, error: null, steps: [] };
  const certificateManager = new OPCUACertificateManager({
    rootFolder: args.pki, automaticallyAcceptUnknownCertificate: false,
  });
  await certificateManager.initialize();
  if (args.trustServer) {
    await certificateManager.trustCertificate(fs.readFileSync(args.trustServer));
  }
  const client = OPCUAClient.create({
    applicationName: "node-opcua-interop",
    applicationUri: args.applicationUri || "urn:cdpr-gateway-interop:node",
    securityMode: MessageSecurityMode[args.mode || "None"],
    securityPolicy: SecurityPolicy[args.policy || "None"],
    certificateFile: args.certificate, privateKeyFile: args.privateKey,
    clientCertificateManager: certificateManager,
    // Given the server certificate, the client skips endpoint discovery and opens the
    // channel with exactly the policy and mode asked for: only the server can refuse.
    serverCertificate: args.serverCertificate ? fs.readFileSync(args.serverCertificate) : undefined,
    endpointMustExist: false,
    connectionStrategy: { maxRetry: 0, initialDelay: 100, maxDelay: 200 },
    requestedSessionTimeout: 30000,
  });
  const started = Date.now();
  let session;
  try {
    await client.connect(args.endpoint);
    const identity = args.user
      ? { type: UserTokenType.UserName, userName: args.user, password: args.password }
      : { type: UserTokenType.Anonymous };
    session = await client.createSession(identity);
    result.connected = true;
  } catch (error) {
    result.error = statusName(error);
    result.error_text = String(error.message || error).split("\n")[0];
  }
  result.connect_s = (Date.now() - started) / 1000;
  if (session) {
    try {
      const ns = (await session.readNamespaceArray()).indexOf("urn:cdpr-gateway");
      const robot = args.robot || "cdpr1";
      const node = (name) => `ns=${ns};s=CDPR.${robot}.Detector${name ? "." + name : ""}`;
      for (const step of args.steps || []) {
        const out = { op: step.op, ok: true, status: "Good" };
        try {
          await runStep(session, step, node, out);
        } catch (error) {
          out.ok = false;
          out.status = statusName(error);
        }
        result.steps.push(out);
      }
    } finally {
      await session.close().catch(() => {});
    }
  }
  await client.disconnect().catch(() => {});
  result.log = logged.join("").split("\n").filter((line) => line.trim()).slice(-40);
  return result;
}

async function runStep(session, step, node, out) {
  switch (step.op) {
    case "browse": {
      const browsed = await session.browse({
        nodeId: node(""), browseDirection: BrowseDirection.Forward, resultMask: 63,
        referenceTypeId: "HierarchicalReferences", includeSubtypes: true,
      });
      out.status = browsed.statusCode.name;
      out.names = browsed.references.map((r) => r.browseName.name).sort();
      break;
    }
    case "read": {
      const names = step.names;
      const values = await session.read(names.map((n) => ({ nodeId: node(n), attributeId: AttributeIds.Value })));
      out.values = {};
      names.forEach((n, i) => {
        const v = values[i].value.value;
        // Float[4] arrives as a Float32Array; UInt64 as [high, low].
        out.values[n] = v instanceof Float32Array ? Array.from(v) : v;
      });
      out.statuses = values.map((v) => v.statusCode.name);
      break;
    }
    case "attributes": {
      // What the session may do, as the server tells this client.
      const [executable, accessLevel, userAccessLevel] = await session.read([
        { nodeId: node("Recalibrate"), attributeId: AttributeIds.UserExecutable },
        { nodeId: node("SafeToProceed"), attributeId: AttributeIds.AccessLevel },
        { nodeId: node("SafeToProceed"), attributeId: AttributeIds.UserAccessLevel },
      ]);
      out.user_executable = executable.value.value;
      out.access_level = accessLevel.value.value;
      out.user_access_level = userAccessLevel.value.value;
      break;
    }
    case "write": {
      const status = await session.write({
        nodeId: node("SafeToProceed"), attributeId: AttributeIds.Value,
        value: { value: { dataType: DataType.Boolean, value: true } },
      });
      out.ok = status === StatusCodes.Good;
      out.status = status.name;
      break;
    }
    case "call": {
      const called = await session.call({ objectId: node(""), methodId: node("Recalibrate"), inputArguments: [] });
      out.ok = called.statusCode === StatusCodes.Good;
      out.status = called.statusCode.name;
      out.output = (called.outputArguments || []).map((a) => a.value);
      break;
    }
    case "bigread": {
      const nodes = [];
      for (let i = 0; i < step.count; i++) nodes.push({ nodeId: node("Heartbeat"), attributeId: AttributeIds.Value });
      const values = await session.read(nodes);
      out.results = values.length;
      break;
    }
    case "limits": {
      const base = "ns=0;i=";
      const ids = { MaxNodesPerRead: 11705, MaxNodesPerBrowse: 11710, MaxMonitoredItemsPerCall: 11714 };
      const names = Object.keys(ids);
      const values = await session.read(names.map((n) => ({ nodeId: base + ids[n], attributeId: AttributeIds.Value })));
      out.limits = {};
      names.forEach((n, i) => { out.limits[n] = values[i].value.value; });
      break;
    }
    case "subscribe": {
      const subscription = await session.createSubscription2({
        requestedPublishingInterval: step.interval_ms, requestedMaxKeepAliveCount: 10,
        requestedLifetimeCount: 100, maxNotificationsPerPublish: 100, publishingEnabled: true, priority: 1,
      });
      out.revised_publishing_interval_ms = subscription.publishingInterval;
      const item = await subscription.monitor(
        { nodeId: node("State"), attributeId: AttributeIds.Value },
        { samplingInterval: step.interval_ms, discardOldest: true, queueSize: 1 },
        TimestampsToReturn.Both);
      out.first_value = await new Promise((resolve, reject) => {
        const timer = setTimeout(() => reject(new Error("no notification within 10 s")), 10000);
        item.once("changed", (dataValue) => { clearTimeout(timer); resolve(dataValue.value.value); });
      });
      out.revised_sampling_interval_ms = item.monitoringParameters.samplingInterval;
      await subscription.terminate();
      break;
    }
    default:
      throw new Error(`unknown step ${step.op}`);
  }
}

main().then(
  (result) => { console.log(JSON.stringify(result)); process.exit(0); },
  (error) => { console.error(error); process.exit(1); },
);
