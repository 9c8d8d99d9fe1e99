//! A small deterministic tokenizer for instructions: lower-cased words, each hashed (FNV-1a)
//! into the vocabulary. No vocabulary file, nothing to download; id 0 is padding.

/// The 64-bit FNV-1a hash of `bytes` (Fowler, Noll and Vo; offset basis 0xcbf29ce484222325,
/// prime 0x100000001b3): instruction words here, F/T windows in the force encoders' cache.
pub(crate) fn fnv1a(bytes: impl IntoIterator<Item = u8>) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// Padding id.
pub const PAD: u32 = 0;

/// Token ids and a validity mask of fixed length.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tokens {
    /// `max_len` ids, padded with [`PAD`].
    pub ids: Vec<u32>,
    /// Which positions hold a real token.
    pub valid: Vec<bool>,
}

/// Word-hashing tokenizer.
#[derive(Debug, Clone, Copy)]
pub struct Tokenizer {
    vocab_size: usize,
    max_len: usize,
}

impl Tokenizer {
    /// A tokenizer into ids `1..vocab_size` keeping `max_len` tokens.
    pub fn new(vocab_size: usize, max_len: usize) -> Self {
        Self {
            vocab_size,
            max_len,
        }
    }

    fn word_id(&self, word: &str) -> u32 {
        1 + (fnv1a(word.bytes()) % (self.vocab_size as u64 - 1)) as u32
    }

    /// Tokenise `text`: split on anything not alphanumeric, lower-case, hash, pad or truncate.
    /// An empty instruction still gets one valid token so attention always has a key.
    pub fn encode(&self, text: &str) -> Tokens {
        let mut ids: Vec<u32> = text
            .split(|c: char| !c.is_alphanumeric())
            .filter(|w| !w.is_empty())
            .map(|w| self.word_id(&w.to_lowercase()))
            .take(self.max_len)
            .collect();
        if ids.is_empty() {
            ids.push(self.word_id(""));
        }
        let n = ids.len();
        ids.resize(self.max_len, PAD);
        let valid = (0..self.max_len).map(|i| i < n).collect();
        Tokens { ids, valid }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deterministic_padded_and_case_blind() {
        let t = Tokenizer::new(512, 8);
        let a = t.encode("Insert the plug into the socket");
        let b = t.encode("insert  the PLUG, into the socket!");
        assert_eq!(a, b);
        assert_eq!(a.ids.len(), 8);
        assert_eq!(a.valid.iter().filter(|v| **v).count(), 6);
        assert_eq!(a.ids[1], a.ids[4]); // "the" twice
        assert!(a.ids[..6].iter().all(|&i| (1..512).contains(&i)));
        assert_eq!(&a.ids[6..], &[PAD, PAD]);
        assert_ne!(
            t.encode("push the button").ids,
            t.encode("erase the board").ids
        );
        assert_eq!(t.encode("").valid.iter().filter(|v| **v).count(), 1);
    }
}
