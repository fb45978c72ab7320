// Reading clouds in the browser: PLY (ascii, binary little/big endian; vertices and optional
// faces) and XYZ-like text (three numbers a line). Positions come back as Float64Array
// (3 per point) so that the caller can recentre before dropping to float32.

const TYPE_SIZE = {
  char: 1, int8: 1, uchar: 1, uint8: 1,
  short: 2, int16: 2, ushort: 2, uint16: 2,
  int: 4, int32: 4, uint: 4, uint32: 4,
  float: 4, float32: 4, double: 8, float64: 8,
};

function reader(view, little) {
  const get = {
    char: (o) => view.getInt8(o), int8: (o) => view.getInt8(o),
    uchar: (o) => view.getUint8(o), uint8: (o) => view.getUint8(o),
    short: (o) => view.getInt16(o, little), int16: (o) => view.getInt16(o, little),
    ushort: (o) => view.getUint16(o, little), uint16: (o) => view.getUint16(o, little),
    int: (o) => view.getInt32(o, little), int32: (o) => view.getInt32(o, little),
    uint: (o) => view.getUint32(o, little), uint32: (o) => view.getUint32(o, little),
    float: (o) => view.getFloat32(o, little), float32: (o) => view.getFloat32(o, little),
    double: (o) => view.getFloat64(o, little), float64: (o) => view.getFloat64(o, little),
  };
  return (type) => {
    const fn = get[type];
    if (!fn) throw new Error(`PLY: unknown property type ${type}`);
    return fn;
  };
}

function parseHeader(bytes) {
  const limit = Math.min(bytes.length, 65536);
  const text = new TextDecoder("latin1").decode(bytes.subarray(0, limit));
  const m = /end_header\r?\n/.exec(text);
  if (!text.startsWith("ply") || !m) throw new Error("not a PLY file (no ply … end_header)");
  const elements = [];
  let format = null;
  for (const raw of text.slice(0, m.index).split(/\r?\n/)) {
    const t = raw.trim().split(/\s+/);
    if (t[0] === "format") format = t[1];
    else if (t[0] === "element") elements.push({ name: t[1], count: Number(t[2]), props: [] });
    else if (t[0] === "property" && elements.length) {
      const el = elements[elements.length - 1];
      if (t[1] === "list") el.props.push({ name: t[4], list: true, countType: t[2], type: t[3] });
      else el.props.push({ name: t[2], list: false, type: t[1] });
    }
  }
  if (!["ascii", "binary_little_endian", "binary_big_endian"].includes(format)) {
    throw new Error(`PLY: unsupported format ${format}`);
  }
  return { format, elements, bodyStart: m.index + m[0].length };
}

function pushFace(faces, idx) {
  for (let j = 1; j + 1 < idx.length; j++) faces.push(idx[0], idx[j], idx[j + 1]); // fan
}

/** Parse PLY bytes: {positions: Float64Array(3n), faces: Uint32Array(3f) | null}. */
export function parsePly(buffer) {
  const bytes = new Uint8Array(buffer);
  const { format, elements, bodyStart } = parseHeader(bytes);
  const vertexEl = elements.find((e) => e.name === "vertex");
  if (!vertexEl) throw new Error("PLY: no vertex element");
  const axes = ["x", "y", "z"].map((a) => vertexEl.props.findIndex((p) => p.name === a));
  if (axes.some((i) => i < 0)) throw new Error("PLY: vertices lack x, y or z");
  const positions = new Float64Array(vertexEl.count * 3);
  const faces = [];
  let hasFaces = false;

  if (format === "ascii") {
    const body = new TextDecoder("latin1").decode(bytes.subarray(bodyStart));
    const tok = body.split(/\s+/).filter((s) => s.length);
    let k = 0;
    for (const el of elements) {
      for (let i = 0; i < el.count; i++) {
        for (let p = 0; p < el.props.length; p++) {
          const prop = el.props[p];
          if (prop.list) {
            const n = Number(tok[k++]);
            const idx = tok.slice(k, k + n).map(Number);
            k += n;
            if (el.name === "face" && prop.name.startsWith("vertex_ind")) {
              hasFaces = true;
              pushFace(faces, idx);
            }
          } else {
            const v = Number(tok[k++]);
            if (el === vertexEl) {
              const a = axes.indexOf(p);
              if (a >= 0) positions[i * 3 + a] = v;
            }
          }
        }
      }
    }
  } else {
    const view = new DataView(buffer);
    const get = reader(view, format === "binary_little_endian");
    let o = bodyStart;
    for (const el of elements) {
      const fixed = el.props.every((p) => !p.list);
      if (el === vertexEl && fixed) {
        // fast path: fixed-size vertex records
        const offs = [];
        let stride = 0;
        for (const p of el.props) {
          offs.push(stride);
          stride += TYPE_SIZE[p.type];
        }
        const fns = axes.map((a) => get(el.props[a].type));
        for (let i = 0; i < el.count; i++, o += stride) {
          for (let a = 0; a < 3; a++) positions[i * 3 + a] = fns[a](o + offs[axes[a]]);
        }
        continue;
      }
      for (let i = 0; i < el.count; i++) {
        for (let p = 0; p < el.props.length; p++) {
          const prop = el.props[p];
          if (prop.list) {
            const n = get(prop.countType)(o);
            o += TYPE_SIZE[prop.countType];
            const fn = get(prop.type);
            const size = TYPE_SIZE[prop.type];
            const idx = new Array(n);
            for (let j = 0; j < n; j++, o += size) idx[j] = fn(o);
            if (el.name === "face" && prop.name.startsWith("vertex_ind")) {
              hasFaces = true;
              pushFace(faces, idx);
            }
          } else {
            const v = get(prop.type)(o);
            o += TYPE_SIZE[prop.type];
            if (el === vertexEl) {
              const a = axes.indexOf(p);
              if (a >= 0) positions[i * 3 + a] = v;
            }
          }
        }
      }
    }
  }
  return { positions, faces: hasFaces ? Uint32Array.from(faces) : null };
}

/** Parse XYZ/TXT/PTS/CSV text: every line with at least three numbers is a point. */
export function parseXyz(buffer) {
  const text = new TextDecoder().decode(buffer);
  const out = [];
  for (const line of text.split(/\r?\n/)) {
    if (!line || line[0] === "#" || line.startsWith("//")) continue;
    const t = line.trim().split(/[\s,;]+/);
    if (t.length < 3) continue;
    const x = Number(t[0]), y = Number(t[1]), z = Number(t[2]);
    if (Number.isFinite(x) && Number.isFinite(y) && Number.isFinite(z)) out.push(x, y, z);
  }
  return { positions: Float64Array.from(out), faces: null };
}

/** The points of an uploaded file, or null when the browser cannot read its format. */
export function parseCloudFile(name, buffer) {
  const ext = name.toLowerCase().split(".").pop();
  if (ext === "ply") return parsePly(buffer);
  if (["xyz", "txt", "pts", "csv"].includes(ext)) return parseXyz(buffer);
  return null;
}
