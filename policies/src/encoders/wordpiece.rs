//! BERT's uncased WordPiece tokenizer (`BertNormalizer` + `BertPreTokenizer` + `WordPiece`, with
//! `[CLS] ... [SEP]` around each prompt), read from a `vocab.txt`.
//!
//! Differences from the Hugging Face tokenizer, all outside plain-ASCII prompts: accents are
//! stripped only where the text already holds combining marks (no Unicode NFD decomposition), and
//! only ASCII punctuation splits words.

use std::collections::HashMap;
use std::path::Path;

use crate::error::{Error, Result, invalid};

const MAX_CHARS_PER_WORD: usize = 100;

#[derive(Debug, Clone)]
pub struct WordPiece {
    vocab: HashMap<String, u32>,
    unk: u32,
    cls: u32,
    sep: u32,
    pad: u32,
}

impl WordPiece {
    /// One token per line; the line number is the id.
    pub fn from_vocab_lines(text: &str) -> Result<Self> {
        let vocab: HashMap<String, u32> =
            text.lines().enumerate().map(|(i, t)| (t.to_string(), i as u32)).collect();
        let id = |t: &str| {
            vocab
                .get(t)
                .copied()
                .ok_or_else(|| invalid("WordPiece vocabulary", format!("no {t} token")))
        };
        Ok(Self {
            unk: id("[UNK]")?,
            cls: id("[CLS]")?,
            sep: id("[SEP]")?,
            pad: id("[PAD]")?,
            vocab,
        })
    }

    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| Error::Io { path: path.to_path_buf(), source })?;
        Self::from_vocab_lines(&text)
    }

    pub fn pad_id(&self) -> u32 {
        self.pad
    }

    /// `[CLS]` + word pieces + `[SEP]`, truncated to `max_len` tokens (keeping `[SEP]`).
    pub fn encode(&self, text: &str, max_len: usize) -> Vec<u32> {
        let mut ids = vec![self.cls];
        for word in pre_tokenize(&normalize(text)) {
            ids.extend(self.word_pieces(&word));
        }
        ids.truncate(max_len.max(2) - 1);
        ids.push(self.sep);
        ids
    }

    /// Greedy longest-match-first; a word with an unmatchable piece becomes `[UNK]`.
    fn word_pieces(&self, word: &str) -> Vec<u32> {
        let chars: Vec<char> = word.chars().collect();
        if chars.len() > MAX_CHARS_PER_WORD {
            return vec![self.unk];
        }
        let mut pieces = Vec::new();
        let mut start = 0;
        while start < chars.len() {
            let mut end = chars.len();
            let found = loop {
                if end == start {
                    break None;
                }
                let piece: String = chars[start..end].iter().collect();
                let piece = if start > 0 { format!("##{piece}") } else { piece };
                if let Some(&id) = self.vocab.get(&piece) {
                    break Some(id);
                }
                end -= 1;
            };
            match found {
                Some(id) => pieces.push(id),
                None => return vec![self.unk],
            }
            start = end;
        }
        pieces
    }
}

fn is_cjk(c: char) -> bool {
    matches!(c as u32, 0x4E00..=0x9FFF | 0x3400..=0x4DBF | 0x20000..=0x2A6DF | 0x2A700..=0x2B73F
        | 0x2B740..=0x2B81F | 0x2B820..=0x2CEAF | 0xF900..=0xFAFF | 0x2F800..=0x2FA1F)
}

/// Clean control characters, pad CJK characters, lowercase, drop combining marks.
fn normalize(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        if c == '\0'
            || c == '\u{fffd}'
            || (c.is_control() && !c.is_whitespace())
            || matches!(c as u32, 0x300..=0x36F)
        {
            continue;
        }
        if c.is_whitespace() {
            out.push(' ');
        } else if is_cjk(c) {
            out.extend([' ', c, ' ']);
        } else {
            out.extend(c.to_lowercase());
        }
    }
    out
}

/// Split on whitespace, and around every punctuation character.
fn pre_tokenize(text: &str) -> Vec<String> {
    let mut words = Vec::new();
    for chunk in text.split_whitespace() {
        let mut cur = String::new();
        for c in chunk.chars() {
            if c.is_ascii_punctuation() {
                if !cur.is_empty() {
                    words.push(std::mem::take(&mut cur));
                }
                words.push(c.to_string());
            } else {
                cur.push(c);
            }
        }
        if !cur.is_empty() {
            words.push(cur);
        }
    }
    words
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_words_punctuation_and_subwords() -> Result<()> {
        let vocab = "[PAD]\n[UNK]\n[CLS]\n[SEP]\npick\nup\nthe\ncup\n,\n!\nun\n##aff\n##able\ncafe";
        let wp = WordPiece::from_vocab_lines(vocab)?;
        assert_eq!(
            wp.encode("Pick up\tthe CUP, unaffable!", 32),
            vec![2, 4, 5, 6, 7, 8, 10, 11, 12, 9, 3]
        );
        // Unknown words become [UNK]; combining accents are dropped; truncation keeps [SEP].
        assert_eq!(wp.encode("zebra cafe\u{301}", 32), vec![2, 1, 13, 3]);
        assert_eq!(wp.encode("pick up the cup", 3), vec![2, 4, 3]);
        assert!(WordPiece::from_vocab_lines("a\nb").is_err());
        Ok(())
    }
}
