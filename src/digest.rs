//! Content digests typed by what they hash, so that an artifact's hash and a stage's
//! key cannot be mixed up. Displayed as `blake3:<hex>`; parse(display(x)) == x.

use std::fmt;
use std::marker::PhantomData;
use std::str::FromStr;

/// What a digest hashes: the bytes of a file or artifact, a stage's key, a stage's
/// code fingerprint, a stage's canonical params.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Content {}
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum StageKey {}
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Code {}
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Params {}
/// What built the stages: the crates they link and the compiler (stages/build.rs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Build {}

/// This binary's build identity, as a digest: the crates and the compiler fixed when
/// it was built, and the floating-point arithmetic of the machine it runs on, as
/// stages/src/arithmetic.rs probes it (the same on every x86-64 CPU for one build; the
/// guard should a path that depends on the CPU come back).
pub fn this_build() -> Digest<Build> {
    static BUILD: std::sync::OnceLock<Digest<Build>> = std::sync::OnceLock::new();
    *BUILD.get_or_init(|| {
        let mut hasher = blake3::Hasher::new();
        hasher.update(b"wheelrail-build-v2\0");
        let identity = stages::api::build_identity();
        hasher.update(identity.digest.as_bytes());
        hasher.update(b"\0");
        hasher.update(identity.arithmetic.as_bytes());
        Digest::from_hasher(&hasher)
    })
}

pub struct Digest<K> {
    bytes: [u8; 32],
    kind: PhantomData<K>,
}

impl<K> Clone for Digest<K> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<K> Copy for Digest<K> {}
impl<K> PartialEq for Digest<K> {
    fn eq(&self, o: &Self) -> bool {
        self.bytes == o.bytes
    }
}
impl<K> Eq for Digest<K> {}
impl<K> PartialOrd for Digest<K> {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl<K> Ord for Digest<K> {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        self.bytes.cmp(&o.bytes)
    }
}
impl<K> std::hash::Hash for Digest<K> {
    fn hash<H: std::hash::Hasher>(&self, h: &mut H) {
        self.bytes.hash(h)
    }
}

impl<K> Digest<K> {
    pub fn from_hasher(h: &blake3::Hasher) -> Self {
        Digest {
            bytes: *h.finalize().as_bytes(),
            kind: PhantomData,
        }
    }
    /// A digest kept as its 32 bytes (the stat cache's), not computed here.
    pub fn from_raw(bytes: [u8; 32]) -> Self {
        Digest { bytes, kind: PhantomData }
    }
    pub fn of_bytes(bytes: &[u8]) -> Self {
        Digest {
            bytes: *blake3::hash(bytes).as_bytes(),
            kind: PhantomData,
        }
    }
    pub fn hex(&self) -> String {
        self.hex_display().to_string()
    }
    /// The hex digits, to format without allocating them first.
    pub fn hex_display(&self) -> impl fmt::Display {
        blake3::Hash::from_bytes(self.bytes).to_hex()
    }
    /// The hex digits, lent to `f` without allocating them.
    pub fn with_hex<R>(&self, f: impl FnOnce(&str) -> R) -> R {
        f(blake3::Hash::from_bytes(self.bytes).to_hex().as_str())
    }
    /// The first 8 hex digits, for log lines.
    pub fn short(&self) -> String {
        self.hex()[..8].to_owned()
    }
    pub fn as_bytes(&self) -> &[u8; 32] {
        &self.bytes
    }
}

impl<K> fmt::Display for Digest<K> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "blake3:{}", self.hex())
    }
}

impl<K> fmt::Debug for Digest<K> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "blake3:{}", self.short())
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
#[error("`{0}` is not a digest of the form blake3:<64 hex digits>")]
pub struct ParseDigestError(String);

/// Each byte's value as a hex digit (either case), or 0xff.
const HEX_VALUE: [u8; 256] = {
    let mut table = [0xff; 256];
    let mut c = 0;
    while c < 256 {
        table[c] = match c as u8 {
            b @ b'0'..=b'9' => b - b'0',
            b @ b'a'..=b'f' => b - b'a' + 10,
            b @ b'A'..=b'F' => b - b'A' + 10,
            _ => 0xff,
        };
        c += 1;
    }
    table
};

impl<K> FromStr for Digest<K> {
    type Err = ParseDigestError;
    /// Decoded here rather than by `blake3::Hash::from_hex`: a thousand experiments put
    /// some sixty thousand digests in the lock's parsed copy, and its per-digit
    /// dispatch was most of reading them.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || ParseDigestError(s.to_owned());
        let hex = s.strip_prefix("blake3:").ok_or_else(bad)?.as_bytes();
        if hex.len() != 64 {
            return Err(bad());
        }
        let mut bytes = [0u8; 32];
        // a non-digit sets the high bits of `invalid`: one test at the end
        let mut invalid = 0u8;
        for (byte, pair) in bytes.iter_mut().zip(hex.chunks_exact(2)) {
            let (hi, lo) = (HEX_VALUE[pair[0] as usize], HEX_VALUE[pair[1] as usize]);
            invalid |= hi | lo;
            *byte = hi << 4 | lo & 0x0f;
        }
        if invalid & 0xf0 != 0 {
            return Err(bad());
        }
        Ok(Digest { bytes, kind: PhantomData })
    }
}

impl<K> serde::Serialize for Digest<K> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.to_string())
    }
}

/// Reads a digest from the text the deserializer has at hand, without copying it
/// into a `String` first (the lock's parsed copy holds tens of thousands).
struct DigestVisitor<K>(PhantomData<K>);

impl<K> serde::de::Visitor<'_> for DigestVisitor<K> {
    type Value = Digest<K>;
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("a digest of the form blake3:<64 hex digits>")
    }
    fn visit_str<E: serde::de::Error>(self, s: &str) -> Result<Self::Value, E> {
        s.parse().map_err(E::custom)
    }
}

impl<'de, K> serde::Deserialize<'de> for Digest<K> {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_str(DigestVisitor(PhantomData))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn display_parse_round_trip() {
        let d: Digest<Content> = Digest::of_bytes(b"wheelrail");
        let back: Digest<Content> = d.to_string().parse().unwrap();
        assert_eq!(d, back);
        assert!(d.to_string().starts_with("blake3:"));
        assert!("sha256:00".parse::<Digest<Content>>().is_err());
        assert!("blake3:zz".parse::<Digest<Content>>().is_err());
        // the decoder takes either case, and nothing but 64 hex digits
        let upper = format!("blake3:{}", d.hex().to_uppercase());
        assert_eq!(upper.parse::<Digest<Content>>(), Ok(d));
        let mut odd = d.to_string();
        odd.replace_range(70..71, "g");
        assert!(odd.parse::<Digest<Content>>().is_err());
        assert!(d.to_string()[..70].parse::<Digest<Content>>().is_err());
        assert!(format!("{d}0").parse::<Digest<Content>>().is_err());
        // and a digest reads back from JSON and YAML text
        let json = serde_json::to_string(&d).unwrap();
        assert_eq!(serde_json::from_str::<Digest<Content>>(&json).unwrap(), d);
        let yaml = serde_yaml_ng::to_string(&d).unwrap();
        assert_eq!(serde_yaml_ng::from_str::<Digest<Content>>(&yaml).unwrap(), d);
        assert!(serde_json::from_str::<Digest<Content>>("7").is_err());
    }
}
