// Per-point measures for colouring and the numbers panel: k nearest neighbours on a hashed
// uniform grid, nearest-neighbour spacing (and its coefficient of variation, the definition
// of pcsnet.sampling.spacing_cv), and the raw saliency of Eq. 14 (distance to the
// least-squares plane of the k nearest neighbours).

/** A hashed grid over positions (Float32Array or Float64Array, 3 per point). */
export function buildGrid(pos) {
  const n = pos.length / 3;
  const lo = [Infinity, Infinity, Infinity];
  const hi = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < n; i++) {
    for (let a = 0; a < 3; a++) {
      const v = pos[i * 3 + a];
      if (v < lo[a]) lo[a] = v;
      if (v > hi[a]) hi[a] = v;
    }
  }
  const diag = Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) || 1;
  const ext = hi.map((h, a) => Math.max(h - lo[a], diag * 1e-3));
  const cell = Math.cbrt((ext[0] * ext[1] * ext[2]) / Math.max(n, 1)) * 1.5;
  const size = Math.max(16, 2 * n);
  const key = (ix, iy, iz) => {
    const h = (Math.imul(ix, 73856093) ^ Math.imul(iy, 19349663) ^ Math.imul(iz, 83492791)) >>> 0;
    return h % size;
  };
  const cellOf = new Int32Array(n * 3);
  const bucket = new Uint32Array(n);
  const start = new Uint32Array(size + 1);
  for (let i = 0; i < n; i++) {
    const c = [0, 1, 2].map((a) => Math.floor((pos[i * 3 + a] - lo[a]) / cell));
    cellOf.set(c, i * 3);
    bucket[i] = key(c[0], c[1], c[2]);
    start[bucket[i] + 1]++;
  }
  for (let b = 0; b < size; b++) start[b + 1] += start[b];
  const items = new Uint32Array(n);
  const fill = start.slice(0, size);
  for (let i = 0; i < n; i++) items[fill[bucket[i]]++] = i;
  return { pos, n, cell, key, cellOf, start, items, seen: new Int32Array(size).fill(-1), queries: 0 };
}

/** Indices and squared distances of the k nearest other points of point i. */
export function knn(grid, i, k) {
  const { pos, cell, key, cellOf, start, items, seen } = grid;
  const stamp = grid.queries++; // marks the buckets this query has scanned
  const px = pos[i * 3], py = pos[i * 3 + 1], pz = pos[i * 3 + 2];
  const cx = cellOf[i * 3], cy = cellOf[i * 3 + 1], cz = cellOf[i * 3 + 2];
  const bestD = new Float64Array(k).fill(Infinity);
  const bestI = new Int32Array(k).fill(-1);
  for (let r = 0; r < 64; r++) {
    for (let dx = -r; dx <= r; dx++) {
      for (let dy = -r; dy <= r; dy++) {
        for (let dz = -r; dz <= r; dz++) {
          if (Math.max(Math.abs(dx), Math.abs(dy), Math.abs(dz)) !== r) continue; // shell only
          const b = key(cx + dx, cy + dy, cz + dz);
          if (seen[b] === stamp) continue; // cells can share a bucket: scan each bucket once
          seen[b] = stamp;
          for (let s = start[b]; s < start[b + 1]; s++) {
            const j = items[s];
            if (j === i) continue;
            const ex = pos[j * 3] - px, ey = pos[j * 3 + 1] - py, ez = pos[j * 3 + 2] - pz;
            const d = ex * ex + ey * ey + ez * ez;
            if (d >= bestD[k - 1]) continue;
            let p = k - 1;
            while (p > 0 && bestD[p - 1] > d) {
              bestD[p] = bestD[p - 1];
              bestI[p] = bestI[p - 1];
              p--;
            }
            bestD[p] = d;
            bestI[p] = j;
          }
        }
      }
    }
    // every point closer than r·cell lies in the shells scanned so far
    if (bestI[k - 1] >= 0 && bestD[k - 1] <= (r * cell) ** 2) break;
  }
  return { index: bestI, dist2: bestD };
}

/** Nearest-neighbour distance of every point (Float32Array). */
export function nearestSpacing(grid) {
  const out = new Float32Array(grid.n);
  if (grid.n < 2) return out;
  for (let i = 0; i < grid.n; i++) out[i] = Math.sqrt(knn(grid, i, 1).dist2[0]);
  return out;
}

/** std / mean of the spacing (population std), as pcsnet.sampling.spacing_cv. */
export function coefficientOfVariation(values) {
  let s = 0, s2 = 0;
  for (const v of values) {
    s += v;
    s2 += v * v;
  }
  const mean = s / values.length;
  const variance = Math.max(s2 / values.length - mean * mean, 0);
  return Math.sqrt(variance) / Math.max(mean, 1e-12);
}

// eigenvector of the smallest eigenvalue of a symmetric 3x3 matrix [a, b, c; b, d, e; c, e, f]
function smallestEigenvector(a, b, c, d, e, f) {
  const p1 = b * b + c * c + e * e;
  const q = (a + d + f) / 3;
  const p2 = (a - q) ** 2 + (d - q) ** 2 + (f - q) ** 2 + 2 * p1;
  const p = Math.sqrt(p2 / 6) || 1e-30;
  const B = [(a - q) / p, b / p, c / p, (d - q) / p, e / p, (f - q) / p];
  const detB =
    B[0] * (B[3] * B[5] - B[4] * B[4]) - B[1] * (B[1] * B[5] - B[4] * B[2]) +
    B[2] * (B[1] * B[4] - B[3] * B[2]);
  const phi = Math.acos(Math.min(1, Math.max(-1, detB / 2))) / 3;
  const lambda = q + 2 * p * Math.cos(phi + (2 * Math.PI) / 3); // the smallest root
  const r0 = [a - lambda, b, c], r1 = [b, d - lambda, e], r2 = [c, e, f - lambda];
  const cross = (u, v) => [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
  let best = [0, 0, 1], bestN = 0;
  for (const v of [cross(r0, r1), cross(r0, r2), cross(r1, r2)]) {
    const nrm = Math.hypot(v[0], v[1], v[2]);
    if (nrm > bestN) {
      bestN = nrm;
      best = v.map((x) => x / nrm);
    }
  }
  return best;
}

/** Raw saliency s_i (Eq. 14): distance of point i to the plane of its k nearest neighbours. */
export function planeDistance(grid, k = 12) {
  const { pos, n } = grid;
  const out = new Float32Array(n);
  if (n <= k) return out;
  for (let i = 0; i < n; i++) {
    const { index } = knn(grid, i, k);
    let mx = 0, my = 0, mz = 0;
    for (const j of index) {
      mx += pos[j * 3];
      my += pos[j * 3 + 1];
      mz += pos[j * 3 + 2];
    }
    mx /= k;
    my /= k;
    mz /= k;
    let a = 0, b = 0, c = 0, d = 0, e = 0, f = 0;
    for (const j of index) {
      const x = pos[j * 3] - mx, y = pos[j * 3 + 1] - my, z = pos[j * 3 + 2] - mz;
      a += x * x; b += x * y; c += x * z; d += y * y; e += y * z; f += z * z;
    }
    const nv = smallestEigenvector(a, b, c, d, e, f);
    out[i] = Math.abs(
      (pos[i * 3] - mx) * nv[0] + (pos[i * 3 + 1] - my) * nv[1] + (pos[i * 3 + 2] - mz) * nv[2],
    );
  }
  return out;
}

/** The q-quantile of values (a sorted copy). */
export function quantile(values, q) {
  const s = Float32Array.from(values).sort();
  return s.length ? s[Math.min(s.length - 1, Math.floor(q * s.length))] : 0;
}
