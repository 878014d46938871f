//! Page headers checked against their column chunk before anything is decoded.
//!
//! The Parquet decoder allocates a page's claimed `uncompressed_page_size` (up to 2 GiB)
//! before it finds out the claim is false. This walks every page header of the chunks to
//! be decoded (Thrift compact protocol, the `PageHeader` struct of parquet-format's
//! `parquet.thrift`) and refuses a page whose sizes the chunk cannot hold: compressed bytes
//! past the chunk's byte range, more values than the row group's rows allow, or more
//! uncompressed bytes than its values can take in any encoding.

use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use parquet::basic::Type as Physical;
use parquet::file::metadata::ColumnChunkMetaData;

use crate::{DatasetError, Result};

/// Bytes per value a page may take beyond the value's own width: at worst 2 bytes for each
/// of the repetition and definition level streams (RLE runs of length 1), which also
/// covers DELTA_BINARY_PACKED's block headers (≤ 14 bytes per 128 values).
const LEVEL_SLACK: u64 = 4;

/// Bytes any page may take beyond its values (level-stream length prefixes,
/// DELTA_BINARY_PACKED's padding of its last miniblock: ≤ 32 values × 8 bytes).
const PAGE_SLACK: u64 = 1024;

/// Nesting depth past which a page header is refused (parquet-format's own structs nest
/// 3 deep; the Thrift reader recurses once per level).
const MAX_DEPTH: u32 = 16;

/// Page types (`parquet.thrift`, `enum PageType`).
const DATA_PAGE: i32 = 0;
const INDEX_PAGE: i32 = 1;
const DICTIONARY_PAGE: i32 = 2;
const DATA_PAGE_V2: i32 = 3;

/// What one page header claims.
#[derive(Debug, Default, PartialEq)]
struct Header {
    kind: i32,
    uncompressed: i32,
    compressed: i32,
    /// `num_values` of the data, dictionary or v2 data page header.
    values: i32,
}

/// The compressions this build decodes: none, Snappy (pyarrow's and polars' default),
/// gzip and zstd (what o2o-audit writes). Brotli and LZ4 are left out of the Parquet
/// crate to save build time (ARCHITECTURE.md, "Build time"); a chunk that uses them is
/// refused by name before its pages are read.
pub const READ_CODECS: &str = "uncompressed, SNAPPY, GZIP or ZSTD";

/// Refuses a column chunk compressed with a codec this build leaves out ([`READ_CODECS`]).
pub(crate) fn check_codec(chunk: &ColumnChunkMetaData, path: &Path) -> Result<()> {
    use parquet::basic::Compression as C;
    match chunk.compression() {
        C::UNCOMPRESSED | C::SNAPPY | C::GZIP(_) | C::ZSTD(_) => Ok(()),
        other => Err(DatasetError::Schema {
            path: path.to_path_buf(),
            column: chunk.column_path().string(),
            expected: format!("a Parquet compression this build reads ({READ_CODECS})"),
            found: format!(
                "{} (rewrite the file with another, e.g. pyarrow.parquet.write_table(table, path, compression=\"zstd\"))",
                codec_name(other)
            ),
        }),
    }
}

fn codec_name(c: parquet::basic::Compression) -> &'static str {
    use parquet::basic::Compression as C;
    match c {
        C::UNCOMPRESSED => "uncompressed",
        C::SNAPPY => "SNAPPY",
        C::GZIP(_) => "GZIP",
        C::LZO => "LZO",
        C::BROTLI(_) => "BROTLI",
        C::LZ4 => "LZ4",
        C::ZSTD(_) => "ZSTD",
        C::LZ4_RAW => "LZ4_RAW",
    }
}

/// Checks every page header of `chunk` (a column chunk of a row group of `group_rows`
/// rows, whose rows hold `per_row` leaf values each) in the file `file` of `size` bytes.
pub(crate) fn check_chunk<R: Read + Seek>(
    file: &mut R,
    size: u64,
    chunk: &ColumnChunkMetaData,
    group_rows: u64,
    per_row: u64,
    path: &Path,
) -> Result<()> {
    let name = chunk.column_path().string();
    let corrupt = |detail: String| DatasetError::Corrupt {
        path: path.to_path_buf(),
        detail: format!("column chunk `{name}`: {detail}"),
    };
    check_codec(chunk, path)?;
    let start = chunk
        .dictionary_page_offset()
        .unwrap_or(chunk.data_page_offset());
    let len = chunk.compressed_size();
    let (Ok(start), Ok(len)) = (u64::try_from(start), u64::try_from(len)) else {
        return Err(corrupt(format!(
            "negative byte range (offset {start}, length {len})"
        )));
    };
    let end = start.saturating_add(len);
    if end > size {
        return Err(corrupt(format!(
            "bytes {start}..{end} lie past the end of the {size}-byte file"
        )));
    }
    file.seek(SeekFrom::Start(start))
        .map_err(|e| DatasetError::io(path, e))?;
    let mut bytes = Vec::new();
    file.take(len)
        .read_to_end(&mut bytes)
        .map_err(|e| DatasetError::io(path, e))?;
    let max_values = group_rows.saturating_mul(per_row.max(1));
    let width = match chunk.column_type() {
        Physical::BOOLEAN => 1,
        Physical::INT32 | Physical::FLOAT => 4,
        Physical::INT64 | Physical::DOUBLE => 8,
        Physical::INT96 => 12,
        Physical::FIXED_LEN_BYTE_ARRAY => chunk.column_descr().type_length().max(0) as u64,
        // Not a type of the dataset schema: the column's type check refuses it.
        Physical::BYTE_ARRAY => return Ok(()),
    };
    let mut at = 0usize;
    let mut data_values = 0u64;
    while at < bytes.len() {
        let offset = start + at as u64;
        let (header, used) = parse_header(&bytes[at..])
            .map_err(|m| corrupt(format!("page header at byte {offset}: {m}")))?;
        at += used;
        let remaining = (bytes.len() - at) as u64;
        let (Ok(compressed), Ok(uncompressed), Ok(values)) = (
            u64::try_from(header.compressed),
            u64::try_from(header.uncompressed),
            u64::try_from(header.values),
        ) else {
            return Err(corrupt(format!(
                "page at byte {offset} declares a negative size or count ({header:?})"
            )));
        };
        if compressed > remaining {
            return Err(corrupt(format!(
                "page at byte {offset} declares {compressed} bytes but the chunk has {remaining} left"
            )));
        }
        at += compressed as usize;
        if header.kind == INDEX_PAGE {
            continue;
        }
        if !matches!(header.kind, DATA_PAGE | DICTIONARY_PAGE | DATA_PAGE_V2) {
            return Err(corrupt(format!(
                "page at byte {offset} has unknown page type {}",
                header.kind
            )));
        }
        if header.kind != DICTIONARY_PAGE {
            data_values = data_values.saturating_add(values);
        }
        if values > max_values || data_values > max_values {
            return Err(DatasetError::TooLarge {
                path: path.to_path_buf(),
                message: format!(
                    "column chunk `{name}`: page at byte {offset} declares {values} values \
                     ({data_values} so far) but its row group of {group_rows} rows holds at most \
                     {max_values}"
                ),
            });
        }
        let most = values
            .saturating_mul(width + LEVEL_SLACK)
            .saturating_add(PAGE_SLACK);
        if uncompressed > most {
            return Err(DatasetError::TooLarge {
                path: path.to_path_buf(),
                message: format!(
                    "column chunk `{name}`: page at byte {offset} declares {uncompressed} bytes \
                     uncompressed for {values} values (at most {most} in any encoding); refusing \
                     to allocate for it"
                ),
            });
        }
    }
    Ok(())
}

/// A Thrift compact-protocol reader over one buffer.
struct Compact<'a> {
    bytes: &'a [u8],
    at: usize,
}

type Parse<T> = std::result::Result<T, String>;

impl Compact<'_> {
    fn byte(&mut self) -> Parse<u8> {
        let b = *self.bytes.get(self.at).ok_or("truncated")?;
        self.at += 1;
        Ok(b)
    }

    fn varint(&mut self) -> Parse<u64> {
        let mut v = 0u64;
        for shift in (0..70).step_by(7) {
            let b = self.byte()?;
            if shift == 63 && b > 1 {
                return Err("varint overflows 64 bits".into());
            }
            v |= u64::from(b & 0x7f) << shift;
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err("varint longer than 10 bytes".into())
    }

    fn zigzag(&mut self) -> Parse<i64> {
        let v = self.varint()?;
        Ok((v >> 1) as i64 ^ -((v & 1) as i64))
    }

    fn i32(&mut self) -> Parse<i32> {
        i32::try_from(self.zigzag()?).map_err(|_| "an i32 field out of range".into())
    }

    fn skip_bytes(&mut self, n: u64) -> Parse<()> {
        let end = (self.at as u64).saturating_add(n);
        if end > self.bytes.len() as u64 {
            return Err("truncated".into());
        }
        self.at = end as usize;
        Ok(())
    }

    /// Skips one value of compact type `ty`.
    fn skip(&mut self, ty: u8, depth: u32) -> Parse<()> {
        if depth > MAX_DEPTH {
            return Err(format!("nested more than {MAX_DEPTH} deep"));
        }
        match ty {
            1 | 2 => Ok(()),
            3 => self.byte().map(drop),
            4..=6 => self.varint().map(drop),
            7 => self.skip_bytes(8),
            8 => {
                let n = self.varint()?;
                self.skip_bytes(n)
            }
            9 | 10 => {
                let h = self.byte()?;
                let n = match h >> 4 {
                    15 => self.varint()?,
                    n => u64::from(n),
                };
                let elem = h & 0x0f;
                self.skip_many(n, elem, depth)
            }
            11 => {
                let n = self.varint()?;
                if n == 0 {
                    return Ok(());
                }
                let kv = self.byte()?;
                for _ in 0..n {
                    self.skip(kv >> 4, depth + 1)?;
                    self.skip(kv & 0x0f, depth + 1)?;
                }
                Ok(())
            }
            12 => self.fields(depth + 1, |_, _, _| Ok(false)),
            t => Err(format!("unknown Thrift type {t}")),
        }
    }

    fn skip_many(&mut self, n: u64, elem: u8, depth: u32) -> Parse<()> {
        // Every element takes at least one byte except booleans-in-lists, which take one too.
        if n > (self.bytes.len() - self.at) as u64 {
            return Err(format!("a list of {n} elements in a shorter header"));
        }
        for _ in 0..n {
            match elem {
                1 | 2 => self.skip(3, depth + 1)?,
                t => self.skip(t, depth + 1)?,
            }
        }
        Ok(())
    }

    /// Reads a struct's fields up to its stop byte; `field(reader, id, type)` reads the
    /// fields it wants (returning true) and the rest are skipped.
    fn fields(
        &mut self,
        depth: u32,
        mut field: impl FnMut(&mut Self, i16, u8) -> Parse<bool>,
    ) -> Parse<()> {
        if depth > MAX_DEPTH {
            return Err(format!("nested more than {MAX_DEPTH} deep"));
        }
        let mut id: i16 = 0;
        loop {
            let h = self.byte()?;
            if h == 0 {
                return Ok(());
            }
            let ty = h & 0x0f;
            id = match h >> 4 {
                0 => i16::try_from(self.zigzag()?).map_err(|_| "field id out of range")?,
                d => id
                    .checked_add(i16::from(d))
                    .ok_or("field id out of range")?,
            };
            if !field(self, id, ty)? {
                self.skip(ty, depth)?;
            }
        }
    }
}

/// Parses a `PageHeader` at the start of `bytes`: the header and its length in bytes.
fn parse_header(bytes: &[u8]) -> Parse<(Header, usize)> {
    let mut r = Compact { bytes, at: 0 };
    let mut h = Header::default();
    let mut seen = [false; 3];
    r.fields(0, |r, id, ty| {
        Ok(match (id, ty) {
            (1..=3, 5) => {
                let v = r.i32()?;
                seen[id as usize - 1] = true;
                match id {
                    1 => h.kind = v,
                    2 => h.uncompressed = v,
                    _ => h.compressed = v,
                }
                true
            }
            // DataPageHeader, DictionaryPageHeader, DataPageHeaderV2: field 1 is num_values.
            (5 | 7 | 8, 12) => {
                r.fields(1, |r, id, ty| {
                    if id == 1 && ty == 5 {
                        h.values = r.i32()?;
                        Ok(true)
                    } else {
                        Ok(false)
                    }
                })?;
                true
            }
            _ => false,
        })
    })?;
    if seen != [true; 3] {
        return Err("lacks its type or sizes".into());
    }
    Ok((h, r.at))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A compact-protocol PageHeader: DATA_PAGE, sizes, a DataPageHeader with num_values.
    fn header(kind: i32, uncompressed: i32, compressed: i32, values: i32) -> Vec<u8> {
        fn zz(v: i32) -> Vec<u8> {
            let mut u = ((v << 1) ^ (v >> 31)) as u32 as u64;
            let mut out = Vec::new();
            loop {
                let b = (u & 0x7f) as u8;
                u >>= 7;
                if u == 0 {
                    out.push(b);
                    return out;
                }
                out.push(b | 0x80);
            }
        }
        let mut b = vec![0x15];
        b.extend(zz(kind));
        b.push(0x15);
        b.extend(zz(uncompressed));
        b.push(0x15);
        b.extend(zz(compressed));
        // field 5 (delta 2 from 3), struct; inside: field 1 i32 num_values, then
        // field 2 i32 encoding, stop.
        b.push(0x2c);
        b.push(0x15);
        b.extend(zz(values));
        b.push(0x15);
        b.extend(zz(0));
        b.push(0);
        b.push(0);
        b
    }

    #[test]
    fn parses_the_sizes_and_value_count_of_a_page_header() {
        let b = header(0, 2_000_000_000, 12, 3);
        let (h, used) = parse_header(&b).unwrap();
        assert_eq!(used, b.len());
        assert_eq!(
            h,
            Header {
                kind: 0,
                uncompressed: 2_000_000_000,
                compressed: 12,
                values: 3
            }
        );
    }

    #[test]
    fn refuses_truncated_and_incomplete_headers() {
        let b = header(0, 100, 12, 3);
        for cut in 0..b.len() {
            assert!(parse_header(&b[..cut]).is_err(), "cut at {cut}");
        }
        // Only the type field, then stop.
        assert!(parse_header(&[0x15, 0x00, 0x00]).is_err());
        // Structs nested past the limit.
        let mut deep = vec![0x1c; 40];
        deep.extend(vec![0; 40]);
        assert!(parse_header(&deep).unwrap_err().contains("nested"));
    }

    /// pyarrow's codecs (tests/fixtures/codecs/: one FrozenLake dataset written by pyarrow
    /// 26 with each): Snappy, gzip and no compression read; Brotli and LZ4 are refused
    /// naming the file, the column and the codec, before any page is decoded.
    #[test]
    fn codecs_outside_the_build_are_refused_by_name() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/codecs");
        for ok in ["none", "snappy", "gzip"] {
            let p = dir.join(format!("{ok}.parquet"));
            let loaded = crate::read_parquet(&p).unwrap_or_else(|e| panic!("{ok}: {e}"));
            assert_eq!(loaded.dataset.len(), 115, "{ok}");
        }
        for (bad, codec) in [("brotli", "BROTLI"), ("lz4", "LZ4")] {
            let p = dir.join(format!("{bad}.parquet"));
            let e = crate::read_parquet(&p).unwrap_err();
            assert!(matches!(e, DatasetError::Schema { .. }), "{e:?}");
            let msg = e.to_string();
            assert!(
                msg.contains(&format!("{bad}.parquet"))
                    && msg.contains(codec)
                    && msg.contains(READ_CODECS),
                "{msg}"
            );
        }
    }
}
