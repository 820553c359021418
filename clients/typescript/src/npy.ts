// Readers for numpy's .npy and .npz files (the formats the service writes), with web APIs only.
// npz members are stored uncompressed by default; deflated ones are inflated with DecompressionStream.

export type NpyValue =
  | { dtype: string; shape: number[]; data: Float32Array | Float64Array | Int32Array | Uint8Array }
  | { dtype: string; shape: number[]; strings: string[] };

const MAGIC = [0x93, 0x4e, 0x55, 0x4d, 0x50, 0x59]; // \x93NUMPY

function header(bytes: Uint8Array): { descr: string; fortran: boolean; shape: number[]; offset: number } {
  if (!MAGIC.every((b, i) => bytes[i] === b)) throw new Error("not a .npy file (bad magic)");
  const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const major = bytes[6] ?? 1;
  const len = major === 1 ? view.getUint16(8, true) : view.getUint32(8, true);
  const start = major === 1 ? 10 : 12;
  const text = new TextDecoder("latin1").decode(bytes.subarray(start, start + len));
  const descr = /'descr':\s*'([^']+)'/.exec(text)?.[1];
  const shapeText = /'shape':\s*\(([^)]*)\)/.exec(text)?.[1];
  if (descr === undefined || shapeText === undefined) throw new Error(`unreadable .npy header: ${text}`);
  const shape = shapeText.split(",").map((s) => s.trim()).filter(Boolean).map(Number);
  return { descr, fortran: /'fortran_order':\s*True/.test(text), shape, offset: start + len };
}

function copy(bytes: Uint8Array, offset: number, nbytes: number): ArrayBuffer {
  // a copy, so the typed array is aligned whatever the member's offset in the file
  return bytes.slice(offset, offset + nbytes).buffer;
}

/** One .npy array: little-endian float32/float64/int32/uint8 as typed arrays, unicode as strings. */
export function readNpy(bytes: Uint8Array): NpyValue {
  const { descr, fortran, shape, offset } = header(bytes);
  if (fortran && shape.length > 1) throw new Error("Fortran-ordered arrays are not supported");
  const count = shape.reduce((a, b) => a * b, 1);
  const unicode = /^[<|]U(\d+)$/.exec(descr);
  if (unicode) {
    const width = Number(unicode[1]);
    const view = new DataView(bytes.buffer, bytes.byteOffset + offset, count * width * 4);
    const strings: string[] = [];
    for (let i = 0; i < count; i++) {
      let s = "";
      for (let k = 0; k < width; k++) {
        const cp = view.getUint32((i * width + k) * 4, true);
        if (cp === 0) break;
        s += String.fromCodePoint(cp);
      }
      strings.push(s);
    }
    return { dtype: descr, shape, strings };
  }
  switch (descr) {
    case "<f4":
      return { dtype: descr, shape, data: new Float32Array(copy(bytes, offset, count * 4)) };
    case "<f8":
      return { dtype: descr, shape, data: new Float64Array(copy(bytes, offset, count * 8)) };
    case "<i4":
      return { dtype: descr, shape, data: new Int32Array(copy(bytes, offset, count * 4)) };
    case "|u1":
    case "|b1":
      return { dtype: descr, shape, data: new Uint8Array(copy(bytes, offset, count)) };
    default:
      throw new Error(`unsupported .npy dtype ${descr}`);
  }
}

async function inflateRaw(data: Uint8Array): Promise<Uint8Array> {
  const stream = new Blob([data.slice()]).stream().pipeThrough(new DecompressionStream("deflate-raw"));
  return new Uint8Array(await new Response(stream).arrayBuffer());
}

/** The members of a zip file (the npz container), by name; stored and deflated members. */
export async function readZip(bytes: Uint8Array): Promise<Map<string, Uint8Array>> {
  const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  let eocd = -1;
  for (let i = bytes.length - 22; i >= Math.max(0, bytes.length - 65558); i--) {
    if (view.getUint32(i, true) === 0x06054b50) {
      eocd = i;
      break;
    }
  }
  if (eocd < 0) throw new Error("not a zip file (no end of central directory)");
  let entries = view.getUint16(eocd + 10, true);
  let dir = view.getUint32(eocd + 16, true);
  if (dir === 0xffffffff || entries === 0xffff) throw new Error("zip64 archives are not supported");
  const out = new Map<string, Uint8Array>();
  const names = new TextDecoder();
  while (entries-- > 0) {
    if (view.getUint32(dir, true) !== 0x02014b50) throw new Error("corrupt zip central directory");
    const method = view.getUint16(dir + 10, true);
    const size = view.getUint32(dir + 20, true);
    const nameLen = view.getUint16(dir + 28, true);
    const extraLen = view.getUint16(dir + 30, true);
    const commentLen = view.getUint16(dir + 32, true);
    const local = view.getUint32(dir + 42, true);
    const name = names.decode(bytes.subarray(dir + 46, dir + 46 + nameLen));
    const start = local + 30 + view.getUint16(local + 26, true) + view.getUint16(local + 28, true);
    const raw = bytes.subarray(start, start + size);
    if (method === 0) out.set(name, raw);
    else if (method === 8) out.set(name, await inflateRaw(raw));
    else throw new Error(`zip member ${name} uses compression method ${method}`);
    dir += 46 + nameLen + extraLen + commentLen;
  }
  return out;
}

/** Every array of an .npz file, keyed by member name without ".npy". */
export async function readNpz(bytes: Uint8Array): Promise<Map<string, NpyValue>> {
  const out = new Map<string, NpyValue>();
  for (const [name, data] of await readZip(bytes)) out.set(name.replace(/\.npy$/, ""), readNpy(data));
  return out;
}
