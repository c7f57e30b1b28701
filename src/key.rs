//! A stage's key: blake3 over a canonical encoding of its kind, code fingerprint,
//! params digest and the content hash of every input in binding order. Each part is
//! kept in the lock so that `status` and `explain` can say which one changed.

use crate::canon;
use crate::digest::{Build, Code, Content, Digest, Params, StageKey};

pub struct KeyParts<'a> {
    pub kind: &'a str,
    pub code: Digest<Code>,
    /// The crates the stages link and the compiler: another build, another key.
    pub build: Digest<Build>,
    pub params: Digest<Params>,
    /// (slot, index, content hash) in binding order.
    pub inputs: Vec<(&'a str, usize, Digest<Content>)>,
    /// For a stage that shows its provenance: the key of each input's producer, in
    /// binding order (None for a data file). Empty for every other stage, whose key
    /// is then what it always was.
    pub producers: Vec<Option<Digest<StageKey>>>,
}

impl KeyParts<'_> {
    pub fn key(&self) -> Digest<StageKey> {
        // encoded whole, then hashed in one update (the same bytes as an update per part)
        let mut e = Vec::with_capacity(160 + 56 * self.inputs.len() + 32 * self.producers.len());
        e.extend_from_slice(b"wheelrail-stage-key-v2\0");
        canon::encode_str(&mut e, self.kind);
        e.extend_from_slice(self.code.as_bytes());
        e.extend_from_slice(self.build.as_bytes());
        e.extend_from_slice(self.params.as_bytes());
        e.extend_from_slice(&(self.inputs.len() as u64).to_le_bytes());
        for (slot, index, hash) in &self.inputs {
            canon::encode_str(&mut e, slot);
            e.extend_from_slice(&(*index as u64).to_le_bytes());
            e.extend_from_slice(hash.as_bytes());
        }
        if !self.producers.is_empty() {
            e.extend_from_slice(b"producers\0");
            for p in &self.producers {
                match p {
                    Some(k) => e.extend_from_slice(k.as_bytes()),
                    None => e.push(b'-'),
                };
            }
        }
        let mut h = blake3::Hasher::new();
        h.update(&e);
        Digest::from_hasher(&h)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_part_moves_the_key() {
        let a = Digest::<Content>::of_bytes(b"a");
        let b = Digest::<Content>::of_bytes(b"b");
        let base = KeyParts {
            kind: "k",
            code: Digest::of_bytes(b"c"),
            build: Digest::of_bytes(b"b"),
            params: Digest::of_bytes(b"p"),
            inputs: vec![("x", 0, a), ("x", 1, b)],
            producers: Vec::new(),
        };
        let k = base.key();
        let other_build = KeyParts {
            kind: "k",
            code: Digest::of_bytes(b"c"),
            build: Digest::of_bytes(b"another compiler"),
            params: Digest::of_bytes(b"p"),
            inputs: vec![("x", 0, a), ("x", 1, b)],
            producers: Vec::new(),
        };
        assert_ne!(k, other_build.key());
        let swapped = KeyParts {
            inputs: vec![("x", 0, b), ("x", 1, a)],
            ..base
        };
        assert_ne!(k, swapped.key());
        let other_code = KeyParts {
            kind: "k",
            code: Digest::of_bytes(b"c2"),
            build: Digest::of_bytes(b"b"),
            params: Digest::of_bytes(b"p"),
            inputs: vec![("x", 0, a), ("x", 1, b)],
            producers: Vec::new(),
        };
        assert_ne!(k, other_code.key());
        let other_kind = KeyParts {
            kind: "k2",
            code: Digest::of_bytes(b"c"),
            build: Digest::of_bytes(b"b"),
            params: Digest::of_bytes(b"p"),
            inputs: vec![("x", 0, a), ("x", 1, b)],
            producers: Vec::new(),
        };
        assert_ne!(k, other_kind.key());
        let with_producers = KeyParts {
            kind: "k",
            code: Digest::of_bytes(b"c"),
            build: Digest::of_bytes(b"b"),
            params: Digest::of_bytes(b"p"),
            inputs: vec![("x", 0, a), ("x", 1, b)],
            producers: vec![Some(Digest::of_bytes(b"k1")), None],
        };
        assert_ne!(k, with_producers.key());
        let other_producer = KeyParts {
            producers: vec![Some(Digest::of_bytes(b"k2")), None],
            ..with_producers
        };
        assert_ne!(k, other_producer.key());
    }
}
