'use strict';
// npm ads-client 1.14 (the line Node-RED's ADS nodes use; installed as
// ads-client-v1) with its own defaults against the mock PLC, connected
// directly to the mock's AMS/TCP port as to a router.
// Argument (JSON): {ip, amsNetId, localAmsNetId, localAdsPort, step, ...}
//   step "access":  read/write/decode by name (slot, gateway), errors
//   step "control": WriteControl STOP / RUN and the PLC state it leaves
//   step "notify":  on-change notifications of GVL_CDPR.nSampleCount for seconds
// Prints one JSON line (BigInt as strings).
const ads = require('ads-client-v1');

const args = JSON.parse(process.argv[2]);
const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));
const adsCode = (err) => (err && err.adsErrorInfo ? err.adsErrorInfo.adsErrorCode : null);

async function access(client) {
  const out = {};
  out.sampleCount = (await client.readSymbol('GVL_CDPR.nSampleCount')).value;
  out.torqueSample = (await client.readSymbol(`GVL_CDPR.aTorqueBuffer[${args.slot}]`)).value;
  out.eGateReasonType = (await client.getDataType('E_GateReason')).enumInfo.map((e) => e.name);
  await client.writeSymbol('GVL_CDPR.stGateway', args.gateway);
  out.gateway = (await client.readSymbol('GVL_CDPR.stGateway')).value;
  const handle = await client.createVariableHandle('GVL_CDPR.stGateway');
  out.handle = { size: handle.size, dataType: handle.type };
  out.rawByHandle = (await client.readRawByHandle(handle)).toString('hex');
  await client.deleteVariableHandle(handle);
  try {
    await client.writeSymbol('GVL_CDPR.bMayProceed', true);
    out.refusedWrite = 0;
  } catch (err) {
    out.refusedWrite = adsCode(err);
  }
  try {
    await client.readSymbol('GVL_CDPR.nNoSuchSymbol');
    out.unknownSymbol = 0;
  } catch (err) {
    out.unknownSymbol = adsCode(err);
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
  const before = (await client.readSymbol('GVL_CDPR.nSampleCount')).value;
  await sleep(args.stoppedMs);
  out.stoppedAdvance = (await client.readSymbol('GVL_CDPR.nSampleCount')).value - before;
  await client.startPlc();
  out.afterStart = (await client.readPlcRuntimeState()).adsStateStr;
  const started = (await client.readSymbol('GVL_CDPR.nSampleCount')).value;
  await sleep(args.stoppedMs);
  out.runningAdvance = (await client.readSymbol('GVL_CDPR.nSampleCount')).value - started;
  await sleep(200); // the state notification of the last change arrives
  await states.unsubscribe();
  return out;
}

async function notify(client) {
  const values = [];
  // cycle time 0: check on every PLC cycle; on change (the library's default)
  const subscription = await client.subscribe('GVL_CDPR.nSampleCount',
    (data) => values.push(data.value), 0, true);
  const started = Date.now();
  await sleep(args.seconds * 1000);
  const elapsed = (Date.now() - started) / 1000;
  await subscription.unsubscribe();
  return { values, elapsed };
}

async function main() {
  const client = new ads.Client({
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
    symbolVersion: client.metaData.symbolVersion,
    uploadInfo: client.metaData.uploadInfo,
    deviceName: client.metaData.deviceInfo.deviceName,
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
