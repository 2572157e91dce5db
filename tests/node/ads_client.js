'use strict';
// npm ads-client with its own defaults against the mock PLC, connected directly to
// the mock's AMS/TCP port as to a router. Both majors the field uses are driven
// through one script: 2.x (`ads-client`) and 1.14 (`ads-client-v1`, the line
// Node-RED's ADS nodes use); where their APIs differ, `API[major]` says how.
// Argument (JSON): {major, ip, amsNetId, localAmsNetId, localAdsPort, step, ...}
//   step "access":  read/write/decode by name (slot, gateway), errors
//   step "control": WriteControl STOP / RUN and the PLC state it leaves
//   step "notify":  on-change notifications of GVL_CDPR.nSampleCount for seconds
// Prints one JSON line (BigInt as strings).

const args = JSON.parse(process.argv[2]);
const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

const API = {
  2: {
    Client: () => require('ads-client').Client, // required only for the major in use
    read: (client, name) => client.readValue(name),
    write: (client, name, value) => client.writeValue(name, value),
    enumNames: (type) => type.enumInfos.map((e) => e.name),
    handleType: (handle) => handle.dataType,
    // cycle time 0: check on every PLC cycle; on change
    subscribe: (client, name, callback) => client.subscribe(
      { target: name, callback, cycleTime: 0, sendOnChange: true }),
    adsCode: (err) => (err && err.adsError ? err.adsError.errorCode : null),
    meta: (m) => ({ symbolVersion: m.plcSymbolVersion, uploadInfo: m.plcUploadInfo,
      deviceName: m.plcDeviceInfo.deviceName }),
  },
  1: {
    Client: () => require('ads-client-v1').Client,
    read: (client, name) => client.readSymbol(name),
    write: (client, name, value) => client.writeSymbol(name, value),
    enumNames: (type) => type.enumInfo.map((e) => e.name),
    handleType: (handle) => handle.type,
    subscribe: (client, name, callback) => client.subscribe(name, callback, 0, true),
    adsCode: (err) => (err && err.adsErrorInfo ? err.adsErrorInfo.adsErrorCode : null),
    meta: (m) => ({ symbolVersion: m.symbolVersion, uploadInfo: m.uploadInfo,
      deviceName: m.deviceInfo.deviceName }),
  },
}[args.major];

const count = async (client) => (await API.read(client, 'GVL_CDPR.nSampleCount')).value;

async function access(client) {
  const out = {};
  out.sampleCount = await count(client);
  out.torqueSample = (await API.read(client, `GVL_CDPR.aTorqueBuffer[${args.slot}]`)).value;
  out.eGateReasonType = API.enumNames(await client.getDataType('E_GateReason'));
  await API.write(client, 'GVL_CDPR.stGateway', args.gateway);
  out.gateway = (await API.read(client, 'GVL_CDPR.stGateway')).value;
  const handle = await client.createVariableHandle('GVL_CDPR.stGateway');
  out.handle = { size: handle.size, dataType: API.handleType(handle) };
  out.rawByHandle = (await client.readRawByHandle(handle)).toString('hex');
  await client.deleteVariableHandle(handle);
  try {
    await API.write(client, 'GVL_CDPR.bMayProceed', true);
    out.refusedWrite = 0;
  } catch (err) {
    out.refusedWrite = API.adsCode(err);
  }
  try {
    await API.read(client, 'GVL_CDPR.nNoSuchSymbol');
    out.unknownSymbol = 0;
  } catch (err) {
    out.unknownSymbol = API.adsCode(err);
  }
  return out;
}

async function control(client) {
  // The PLC state (ADS state, device state) as a raw notification of its own.
  const out = { stateNotifications: [] };
  const states = await client.subscribeRaw(0xF100, 0, 4,
    (data) => out.stateNotifications.push(data.value.readUInt16LE(0)), 0, true);
  await client.stopPlc();
  out.afterStop = (await client.readPlcRuntimeState()).adsStateStr;
  const before = await count(client);
  await sleep(args.stoppedMs);
  out.stoppedAdvance = (await count(client)) - before;
  await client.startPlc();
  out.afterStart = (await client.readPlcRuntimeState()).adsStateStr;
  const started = await count(client);
  await sleep(args.stoppedMs);
  out.runningAdvance = (await count(client)) - started;
  await sleep(200); // the state notification of the last change arrives
  await states.unsubscribe();
  return out;
}

async function notify(client) {
  const values = [];
  const subscription = await API.subscribe(client, 'GVL_CDPR.nSampleCount',
    (data) => values.push(data.value));
  const started = Date.now();
  await sleep(args.seconds * 1000);
  const elapsed = (Date.now() - started) / 1000;
  await subscription.unsubscribe();
  return { values, elapsed };
}

async function main() {
  const Client = API.Client();
  const client = new Client({
    targetAmsNetId: args.amsNetId,
    targetAdsPort: 851,
    routerAddress: args.ip,
    routerTcpPort: 48898,
    localAmsNetId: args.localAmsNetId,
    localAdsPort: args.localAdsPort,
  });
  const connection = await client.connect();
  const out = {
    connected: connection.connected,
    plcRuntimeState: client.metaData.plcRuntimeState.adsStateStr,
    ...API.meta(client.metaData),
  };
  const steps = { access, control, notify };
  out.result = await steps[args.step](client);
  await client.disconnect();
  console.log(JSON.stringify(out, (_key, value) => (typeof value === 'bigint' ? value.toString() : value)));
}

main().catch((err) => {
  console.error(err && err.stack ? err.stack : err);
  process.exit(1);
});
