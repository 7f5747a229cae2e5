// A design surface the simulated scanner sweeps in the browser test: a
// horizontal plate at the height where the scanner's optical axis meets
// it STANDOFF metres from the scanner's start pose (the configuration's
// kinematics: the base at BASE_POSE, the arm at ARM_START), spanning the base's
// drive, written as a binary STL in world coordinates. The simulator scans
// it (sim run --part) and processing serve measures coverage on it (--part),
// so the page's coverage colours come from a real mission.
//
//   node plate.mjs CONFIG.yaml OUT.stl Q1,Q2,Q3,Q4,Q5,Q6 X,Y,THETA
import { readFileSync, writeFileSync } from 'node:fs';

const [config, out, armStart, basePose] = process.argv.slice(2);
if (!config || !out || !armStart || !basePose) { console.error('usage: node plate.mjs CONFIG.yaml OUT.stl Q1,..,Q6 X,Y,THETA'); process.exit(2); }
const [bx, by, bt] = basePose.split(',').map(Number);
const yaml = readFileSync(config, 'utf8');
const q = armStart.split(',').map(Number);
const STANDOFF = 0.25;

const fail = (what) => { console.error(`plate.mjs: ${config}: ${what}`); process.exit(1); };
const list = (key) => {
  const m = yaml.match(new RegExp(`^\\s*${key}:\\s*\\[([^\\]]*)\\]`, 'm'));
  if (!m) fail(`no ${key}: [..] line`);
  const v = m[1].split(',').map(Number);
  if (v.some(Number.isNaN)) fail(`${key} is not a list of numbers`);
  return v;
};
// Standard DH rows: `- { a: A, alpha: AL, d: D[, offset: O] }`.
const dh = [...yaml.matchAll(/^\s*-\s*\{([^}]*\balpha:[^}]*)\}/gm)].map(m => {
  const row = Object.fromEntries(m[1].split(',').map(kv => kv.split(':').map(s => s.trim())).map(([k, v]) => [k, Number(v)]));
  return { a: row.a ?? 0, alpha: row.alpha ?? 0, d: row.d ?? 0, offset: row.offset ?? 0 };
});
if (dh.length !== 6 || q.length !== 6 || q.some(Number.isNaN)) fail(`expected 6 DH rows and 6 joints, got ${dh.length} and ${q.length}`);

const mul = (A, B) => A.map((r, i) => B[0].map((_, j) => r.reduce((s, _, k) => s + A[i][k] * B[k][j], 0)));
const dhT = ({ a, alpha, d, offset }, qi) => {
  const [c, s, ca, sa] = [Math.cos(qi + offset), Math.sin(qi + offset), Math.cos(alpha), Math.sin(alpha)];
  return [[c, -s * ca, s * sa, a * c], [s, c * ca, -c * sa, a * s], [0, sa, ca, d], [0, 0, 0, 1]];
};
// x, y, z, roll, pitch, yaw: R = Rz(yaw) Ry(pitch) Rx(roll).
const pose = ([x, y, z, r, p, w]) => {
  const [cr, sr, cp, sp, cw, sw] = [Math.cos(r), Math.sin(r), Math.cos(p), Math.sin(p), Math.cos(w), Math.sin(w)];
  return [[cw * cp, cw * sp * sr - sw * cr, cw * sp * cr + sw * sr, x], [sw * cp, sw * sp * sr + cw * cr, sw * sp * cr - cw * sr, y], [-sp, cp * sr, cp * cr, z], [0, 0, 0, 1]];
};
let worldFromScanner = mul(pose([bx, by, 0, 0, 0, bt]), pose(list('base_from_arm')));
dh.forEach((row, i) => { worldFromScanner = mul(worldFromScanner, dhT(row, q[i])); });
worldFromScanner = mul(worldFromScanner, pose(list('flange_from_scanner')));
const hit = [0, 1, 2].map(k => worldFromScanner[k][3] + STANDOFF * worldFromScanner[k][2]);
if (worldFromScanner[2][2] > -0.2) fail('the scanner does not look down at the start pose');

// 3.6 m x 2.4 m, 6 cm cells, from just behind the hit point forward.
const [x0, x1, y0, y1, z] = [hit[0] - 0.4, hit[0] + 3.2, -1.0, 1.4, hit[2]];
const [nx, ny] = [60, 40];
const tris = [];
const at = (i, j) => [x0 + (x1 - x0) * i / nx, y0 + (y1 - y0) * j / ny, z];
for (let j = 0; j < ny; j++) for (let i = 0; i < nx; i++) {
  tris.push([at(i, j), at(i + 1, j), at(i + 1, j + 1)]);
  tris.push([at(i, j), at(i + 1, j + 1), at(i, j + 1)]);
}
const buf = Buffer.alloc(84 + 50 * tris.length);
buf.write('mobiscan browser-test plate', 0);
buf.writeUInt32LE(tris.length, 80);
tris.forEach((t, n) => {
  const o = 84 + 50 * n;
  buf.writeFloatLE(0, o); buf.writeFloatLE(0, o + 4); buf.writeFloatLE(1, o + 8);
  t.forEach((v, k) => v.forEach((c, m) => buf.writeFloatLE(c, o + 12 + 12 * k + 4 * m)));
});
writeFileSync(out, buf);
console.log(`plate: ${tris.length} triangles at z ${z.toFixed(3)} m, scanner start (${worldFromScanner.slice(0, 3).map(r => r[3].toFixed(3)).join(', ')})`);
