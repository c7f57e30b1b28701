//! Stable hashing apart from `std::hash::Hash`: a canonical, tagged, length-prefixed
//! encoding of YAML values into a blake3 hasher (mapping keys sorted, floats by bits),
//! so a key never depends on map order, formatting or the platform.

use serde_yaml_ng::Value;

pub fn bytes(h: &mut blake3::Hasher, b: &[u8]) {
    h.update(&(b.len() as u64).to_le_bytes());
    h.update(b);
}

pub fn str(h: &mut blake3::Hasher, s: &str) {
    bytes(h, s.as_bytes());
}

pub fn value(h: &mut blake3::Hasher, v: &Value) {
    // encoded whole, then hashed in one update: the same bytes as an update per part,
    // without a hasher call per number (a thousand experiments' params are many)
    let mut encoded = Vec::with_capacity(512);
    encode(&mut encoded, v);
    h.update(&encoded);
}

/// `str`, into an encoding being built.
pub fn encode_str(out: &mut Vec<u8>, s: &str) {
    out.extend_from_slice(&(s.len() as u64).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

fn encode(out: &mut Vec<u8>, v: &Value) {
    match v {
        Value::Null => out.push(b'n'),
        Value::Bool(b) => out.push(if *b { b't' } else { b'f' }),
        Value::Number(n) => {
            if let Some(i) = n.as_i64() {
                out.push(b'i');
                out.extend_from_slice(&i.to_le_bytes());
            } else if let Some(u) = n.as_u64() {
                out.push(b'u');
                out.extend_from_slice(&u.to_le_bytes());
            } else {
                // integral floats hash as integers so that `20` and `20.0` agree
                let f = n.as_f64().unwrap_or(f64::NAN);
                if f.fract() == 0.0 && f.abs() < 9.0e15 {
                    out.push(b'i');
                    out.extend_from_slice(&(f as i64).to_le_bytes());
                } else {
                    out.push(b'd');
                    out.extend_from_slice(&f.to_bits().to_le_bytes());
                }
            }
        }
        Value::String(s) => {
            out.push(b's');
            encode_str(out, s);
        }
        Value::Sequence(seq) => {
            out.push(b'l');
            out.extend_from_slice(&(seq.len() as u64).to_le_bytes());
            for x in seq {
                encode(out, x);
            }
        }
        Value::Mapping(m) => encode_mapping(out, m),
        Value::Tagged(t) => {
            out.push(b'g');
            encode_str(out, &t.tag.to_string());
            encode(out, &t.value);
        }
    }
}

fn encode_mapping(out: &mut Vec<u8>, m: &serde_yaml_ng::Mapping) {
    let mut entries: Vec<(std::borrow::Cow<'_, str>, &Value)> = m.iter().map(|(k, v)| (key_text(k), v)).collect();
    entries.sort_by(|a, b| a.0.cmp(&b.0));
    out.push(b'm');
    out.extend_from_slice(&(entries.len() as u64).to_le_bytes());
    for (k, v) in entries {
        encode_str(out, &k);
        encode(out, v);
    }
}

/// A mapping's encoding, as `value` gives it for the mapping as a value.
pub fn mapping(h: &mut blake3::Hasher, m: &serde_yaml_ng::Mapping) {
    let mut encoded = Vec::with_capacity(512);
    encode_mapping(&mut encoded, m);
    h.update(&encoded);
}

/// A mapping key as YAML writes it (`name` then a newline), without running the emitter
/// for the plain names params use; anything else goes through the emitter. The text is
/// hashed, so both paths must agree (a test checks they do).
fn key_text(k: &Value) -> std::borrow::Cow<'_, str> {
    if let Value::String(s) = k {
        let plain = s.chars().next().is_some_and(|c| c.is_ascii_alphabetic() || c == '_')
            && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
            && !matches!(
                s.to_ascii_lowercase().as_str(),
                "true" | "false" | "null" | "yes" | "no" | "on" | "off" | "y" | "n"
            );
        if plain {
            return format!("{s}\n").into();
        }
    }
    serde_yaml_ng::to_string(k).unwrap_or_default().into()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plain_keys_read_as_the_emitter_writes_them() {
        for k in [
            "friction_coefficient",
            "s_m",
            "x",
            "_a1",
            "True",
            "null",
            "1a",
            "a-b",
            "a b",
            "yes",
            "Y",
        ] {
            let v = Value::String(k.into());
            assert_eq!(key_text(&v), serde_yaml_ng::to_string(&v).unwrap(), "{k}");
        }
        assert_eq!(key_text(&Value::from(3)), serde_yaml_ng::to_string(&Value::from(3)).unwrap());
    }

    fn digest(text: &str) -> blake3::Hash {
        let v: Value = serde_yaml_ng::from_str(text).unwrap();
        let mut h = blake3::Hasher::new();
        value(&mut h, &v);
        h.finalize()
    }

    #[test]
    fn map_order_and_number_spelling_do_not_matter_values_do() {
        assert_eq!(digest("{a: 1, b: 2.5}"), digest("{b: 2.5, a: 1.0}"));
        assert_ne!(digest("{a: 1, b: 2.5}"), digest("{a: 1, b: 2.6}"));
        assert_ne!(digest("[1, 2]"), digest("[2, 1]"));
        assert_ne!(digest("'1'"), digest("1"));
    }

    #[test]
    fn the_encoding_is_the_one_every_lock_was_keyed_with() {
        // the digest the part-by-part hashing of earlier versions gave this value: a
        // change here moves every stage's params digest, and so every key
        let text = "{b: [1, 2.5, -3, 'x y', null, true], a: {c: 20.0, 'd-e': 1e-3}, 7: !t v}";
        assert_eq!(
            digest(text).to_hex().as_str(),
            "029db468580aee75ab7420271f16e92ef2826578ef0a62c7a4dda63909fd6bf4"
        );
    }
}
