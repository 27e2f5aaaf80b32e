//! Crafted `.npy` / `.npz` files for the tests of the size limits: archives that inflate to
//! gigabytes from a few megabytes (built without ever holding the inflated bytes), and
//! archives whose entries claim sizes their data does not have.
//!
//! The deflate streams are written by hand: a stored block with the `.npy` header, then
//! one dynamic-Huffman block in which a run of 258 zero bytes costs 3 bits (a length-258
//! copy at distance 1), so `n` zeros take about `n / 688` bytes.

/// A version-1.0 `.npy` header of `descr` (e.g. `<f4`) and `shape`, padded with spaces and
/// a newline to a multiple of 64 bytes as NumPy writes it.
pub fn npy_header(descr: &str, shape: &[u64]) -> Vec<u8> {
    let dims = match shape {
        [one] => format!("{one},"),
        _ => shape
            .iter()
            .map(|d| d.to_string())
            .collect::<Vec<_>>()
            .join(", "),
    };
    npy_of_dict(
        &format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': ({dims}), }}"),
        &[],
    )
}

/// A version-1.0 `.npy` file whose header is the dict literal `dict`, taken as it is (so a
/// test can write any header, malformed ones included), padded as NumPy pads it, then
/// `data`.
pub fn npy_of_dict(dict: &str, data: &[u8]) -> Vec<u8> {
    let mut dict = dict.to_string();
    while !(10 + dict.len() + 1).is_multiple_of(64) {
        dict.push(' ');
    }
    dict.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out.extend_from_slice(data);
    out
}

/// The values of a `.npy` file, as the zip entry of an `.npz` states and stores them.
#[derive(Debug, Clone)]
pub enum Body {
    /// These bytes, after the header (deflated as stored blocks).
    Bytes(Vec<u8>),
    /// This many zero bytes after the header, deflated to about a 688th of their size; the
    /// entry's sizes and CRC are those of the real inflated data.
    Zeros(u64),
    /// An entry that claims `declared` uncompressed bytes in `compressed` compressed ones,
    /// whose deflate stream ends after the header (the rest is padding): a reader that
    /// reads past the header finds too few bytes.
    Claimed {
        /// The uncompressed size the zip entry states.
        declared: u64,
        /// The compressed size (the bytes really stored).
        compressed: u64,
    },
}

/// One array of an archive: its name (`depth` is stored as `depth.npy`), its `.npy` header
/// ([`npy_header`]) and its values.
#[derive(Debug, Clone)]
pub struct Entry {
    /// The array's name, without `.npy`.
    pub name: String,
    /// The `.npy` header bytes.
    pub header: Vec<u8>,
    /// What follows the header.
    pub body: Body,
}

impl Entry {
    /// An entry of `name` with a header of `descr` and `shape`.
    pub fn new(name: &str, descr: &str, shape: &[u64], body: Body) -> Self {
        Self {
            name: name.to_string(),
            header: npy_header(descr, shape),
            body,
        }
    }
}

/// The bytes of an `.npz` (zip) archive of `entries`, each deflated.
pub fn npz(entries: &[Entry]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut central = Vec::new();
    for entry in entries {
        let (stream, declared, crc) = deflate(entry);
        let name = format!("{}.npy", entry.name);
        let offset = out.len() as u32;
        // Local file header.
        put32(&mut out, 0x0403_4b50);
        put16(&mut out, 20);
        put16(&mut out, 0);
        put16(&mut out, 8);
        put16(&mut out, 0);
        put16(&mut out, 0x21);
        put32(&mut out, crc);
        put32(&mut out, stream.len() as u32);
        put32(&mut out, declared as u32);
        put16(&mut out, name.len() as u16);
        put16(&mut out, 0);
        out.extend_from_slice(name.as_bytes());
        out.extend_from_slice(&stream);
        // Its central directory record.
        put32(&mut central, 0x0201_4b50);
        put16(&mut central, 20);
        put16(&mut central, 20);
        put16(&mut central, 0);
        put16(&mut central, 8);
        put16(&mut central, 0);
        put16(&mut central, 0x21);
        put32(&mut central, crc);
        put32(&mut central, stream.len() as u32);
        put32(&mut central, declared as u32);
        put16(&mut central, name.len() as u16);
        for _ in 0..4 {
            put16(&mut central, 0);
        }
        put32(&mut central, 0);
        put32(&mut central, offset);
        central.extend_from_slice(name.as_bytes());
    }
    let (cd_offset, cd_len) = (out.len() as u32, central.len() as u32);
    out.extend_from_slice(&central);
    put32(&mut out, 0x0605_4b50);
    put16(&mut out, 0);
    put16(&mut out, 0);
    put16(&mut out, entries.len() as u16);
    put16(&mut out, entries.len() as u16);
    put32(&mut out, cd_len);
    put32(&mut out, cd_offset);
    put16(&mut out, 0);
    out
}

fn put16(out: &mut Vec<u8>, v: u16) {
    out.extend_from_slice(&v.to_le_bytes());
}

fn put32(out: &mut Vec<u8>, v: u32) {
    out.extend_from_slice(&v.to_le_bytes());
}

/// The deflate stream of `entry`, its uncompressed size and its CRC-32.
fn deflate(entry: &Entry) -> (Vec<u8>, u64, u32) {
    let mut w = Bits::default();
    let header = &entry.header;
    match &entry.body {
        Body::Bytes(data) => {
            let all: Vec<u8> = header.iter().chain(data).copied().collect();
            let chunks: Vec<&[u8]> = all.chunks(65_535).collect();
            for (i, chunk) in chunks.iter().enumerate() {
                w.stored(chunk, i + 1 == chunks.len());
            }
            if chunks.is_empty() {
                w.stored(&[], true);
            }
            (w.finish(), all.len() as u64, crc32(0, &all))
        }
        Body::Zeros(n) => {
            w.stored(header, false);
            w.zeros(*n);
            let crc = crc32_zeros(crc32(0, header), *n);
            (w.finish(), header.len() as u64 + n, crc)
        }
        Body::Claimed {
            declared,
            compressed,
        } => {
            w.stored(header, true);
            let mut stream = w.finish();
            stream.resize((*compressed as usize).max(stream.len()), 0);
            (stream, *declared, 0)
        }
    }
}

/// A deflate bit stream (least significant bit first).
#[derive(Default)]
struct Bits {
    out: Vec<u8>,
    acc: u64,
    n: u32,
}

impl Bits {
    fn bits(&mut self, value: u32, count: u32) {
        self.acc |= u64::from(value) << self.n;
        self.n += count;
        while self.n >= 8 {
            self.out.push(self.acc as u8);
            self.acc >>= 8;
            self.n -= 8;
        }
    }

    /// A Huffman code of `len` bits (written most significant bit first).
    fn code(&mut self, code: u32, len: u32) {
        let reversed = code.reverse_bits() >> (32 - len);
        self.bits(reversed, len);
    }

    fn align(&mut self) {
        if self.n > 0 {
            self.bits(0, 8 - self.n);
        }
    }

    fn stored(&mut self, data: &[u8], last: bool) {
        self.bits(u32::from(last), 1);
        self.bits(0, 2);
        self.align();
        let len = data.len() as u16;
        self.out.extend_from_slice(&len.to_le_bytes());
        self.out.extend_from_slice(&(!len).to_le_bytes());
        self.out.extend_from_slice(data);
    }

    /// A last, dynamic-Huffman block of `n` zero bytes following other output.
    ///
    /// Literal/length code: 0 → `0`, end of block (256) → `10`, length 258 (285) → `11`;
    /// distance code: 0 (distance 1) → `0`, 1 → `1`.
    fn zeros(&mut self, n: u64) {
        self.bits(1, 1);
        self.bits(2, 2);
        self.bits(286 - 257, 5);
        self.bits(2 - 1, 5);
        // Code-length code: symbol 1 → `0`, 2 → `10`, 18 → `11`, listed in deflate's order
        // 16, 17, 18, 0, 8, 7, 9, 6, 10, 5, 11, 4, 12, 3, 13, 2, 14, 1.
        self.bits(18 - 4, 4);
        let lengths = [0, 0, 2, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 2, 0, 1];
        for l in lengths {
            self.bits(l, 3);
        }
        let one = |w: &mut Self| w.code(0, 1);
        let two = |w: &mut Self| w.code(2, 2);
        let zeros = |w: &mut Self, k: u32| {
            w.code(3, 2);
            w.bits(k - 11, 7);
        };
        // Literal/length lengths: 0 → 1, 1..=255 → 0, 256 → 2, 257..=284 → 0, 285 → 2;
        // distance lengths 1, 1.
        one(self);
        zeros(self, 138);
        zeros(self, 117);
        two(self);
        zeros(self, 28);
        two(self);
        one(self);
        one(self);
        if n > 0 {
            self.code(0, 1);
            let (runs, rest) = ((n - 1) / 258, (n - 1) % 258);
            for _ in 0..runs {
                self.code(3, 2);
                self.code(0, 1);
            }
            for _ in 0..rest {
                self.code(0, 1);
            }
        }
        self.code(2, 2);
    }

    fn finish(mut self) -> Vec<u8> {
        self.align();
        self.out
    }
}

const CRC_POLY: u32 = 0xedb8_8320;

/// CRC-32 (zip's) of `data`, continuing from `crc`.
fn crc32(crc: u32, data: &[u8]) -> u32 {
    let mut r = !crc;
    for &b in data {
        r ^= u32::from(b);
        for _ in 0..8 {
            r = (r >> 1) ^ (CRC_POLY & 0u32.wrapping_sub(r & 1));
        }
    }
    !r
}

/// CRC-32 of `n` zero bytes, continuing from `crc`, without visiting them: the register
/// update for a zero bit is linear over GF(2), so `8n` of them are one matrix power.
fn crc32_zeros(crc: u32, n: u64) -> u32 {
    // Columns: the image of each register bit under one zero bit.
    let mut step = [0u32; 32];
    step[0] = CRC_POLY;
    for (i, col) in step.iter_mut().enumerate().skip(1) {
        *col = 1 << (i - 1);
    }
    let apply = |m: &[u32; 32], v: u32| {
        (0..32)
            .filter(|&i| v >> i & 1 == 1)
            .fold(0, |acc, i| acc ^ m[i])
    };
    let mut reg = !crc;
    let mut power = step;
    let mut bits = n * 8;
    while bits > 0 {
        if bits & 1 == 1 {
            reg = apply(&power, reg);
        }
        let mut squared = [0u32; 32];
        for (i, col) in squared.iter_mut().enumerate() {
            *col = apply(&power, power[i]);
        }
        power = squared;
        bits >>= 1;
    }
    !reg
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_of_zeros_matches_the_bytewise_crc() {
        for n in [0u64, 1, 7, 258, 1000] {
            let start = crc32(0, b"abc");
            assert_eq!(
                crc32_zeros(start, n),
                crc32(start, &vec![0; n as usize]),
                "{n}"
            );
        }
        // The check value of CRC-32.
        assert_eq!(crc32(0, b"123456789"), 0xcbf4_3926);
    }

    #[test]
    fn zeros_take_a_688th_of_their_size() {
        let bytes = npz(&[Entry::new(
            "depth",
            "<f4",
            &[1000, 1000],
            Body::Zeros(4_000_000),
        )]);
        assert!(bytes.len() < 4_000_000 / 680 + 400, "{}", bytes.len());
    }
}
