// The grid kNN, spacing and PLY parsing of the page against slow, obvious twins.
import assert from "node:assert/strict";
import { test } from "node:test";

import { parsePly, parseXyz } from "../clouds.js";
import { buildGrid, coefficientOfVariation, knn, nearestSpacing, planeDistance } from "../geometry.js";

function torus(n, seed = 1) {
  let s = seed;
  const rand = () => ((s = (Math.imul(s, 1103515245) + 12345) >>> 0) / 2 ** 32);
  const pos = new Float64Array(n * 3);
  for (let i = 0; i < n; i++) {
    const u = rand() * 2 * Math.PI, v = rand() * 2 * Math.PI;
    const ring = 1 + 0.35 * Math.cos(v);
    pos.set([ring * Math.cos(u), ring * Math.sin(u), 0.35 * Math.sin(v)], i * 3);
  }
  return pos;
}

function bruteKnn(pos, i, k) {
  const d = [];
  for (let j = 0; j < pos.length / 3; j++) {
    if (j === i) continue;
    const dx = pos[j * 3] - pos[i * 3], dy = pos[j * 3 + 1] - pos[i * 3 + 1], dz = pos[j * 3 + 2] - pos[i * 3 + 2];
    d.push(dx * dx + dy * dy + dz * dz);
  }
  return d.sort((a, b) => a - b).slice(0, k);
}

test("grid kNN equals brute force", () => {
  const pos = torus(3000);
  const grid = buildGrid(pos);
  for (let i = 0; i < 3000; i += 37) {
    const got = Array.from(knn(grid, i, 12).dist2);
    assert.deepEqual(got, bruteKnn(pos, i, 12));
  }
});

test("spacing and its CV: a regular grid scores 0", () => {
  const pos = [];
  for (let x = 0; x < 20; x++) for (let y = 0; y < 20; y++) pos.push(x * 0.1, y * 0.1, 0);
  const spacing = nearestSpacing(buildGrid(Float64Array.from(pos)));
  assert.ok(spacing.every((s) => Math.abs(s - 0.1) < 1e-6));
  assert.ok(coefficientOfVariation(spacing) < 1e-5);
  const i = nearestSpacing(buildGrid(torus(2000)));
  assert.ok(coefficientOfVariation(i) > 0.3); // i.i.d. samples are irregular
});

test("plane distance: zero on a plane, positive off it", () => {
  const pos = [];
  for (let x = 0; x < 15; x++) for (let y = 0; y < 15; y++) pos.push(x, y, 0);
  pos[(7 * 15 + 7) * 3 + 2] = 0.5; // one bump
  const s = planeDistance(buildGrid(Float64Array.from(pos)), 8);
  assert.ok(Math.abs(s[7 * 15 + 7] - 0.5) < 1e-6);
  assert.ok(s[0] < 1e-9);
});

test("PLY ascii and binary read the same points and faces", () => {
  const ascii = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n" +
    "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n" +
    "0 0 0\n1 0 0\n0 1 0.5\n3 0 1 2\n";
  const a = parsePly(new TextEncoder().encode(ascii).buffer);
  assert.deepEqual(Array.from(a.positions), [0, 0, 0, 1, 0, 0, 0, 1, 0.5]);
  assert.deepEqual(Array.from(a.faces), [0, 1, 2]);

  const head = "ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty double x\n" +
    "property double y\nproperty double z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n";
  const h = new TextEncoder().encode(head);
  const buf = new ArrayBuffer(h.length + 72 + 13);
  new Uint8Array(buf).set(h);
  const view = new DataView(buf);
  [0, 0, 0, 1, 0, 0, 0, 1, 0.5].forEach((v, i) => view.setFloat64(h.length + i * 8, v, false));
  view.setUint8(h.length + 72, 3);
  [0, 1, 2].forEach((v, i) => view.setInt32(h.length + 73 + i * 4, v, false));
  const b = parsePly(buf);
  assert.deepEqual(Array.from(b.positions), Array.from(a.positions));
  assert.deepEqual(Array.from(b.faces), [0, 1, 2]);
});

test("XYZ text skips comments and short lines", () => {
  const x = parseXyz(new TextEncoder().encode("# c\n3\n1 2 3\n4,5,6,7\n").buffer);
  assert.deepEqual(Array.from(x.positions), [1, 2, 3, 4, 5, 6]);
});
