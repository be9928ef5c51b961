//! T5's SentencePiece-Unigram tokenizer, read from a Hugging Face `tokenizer.json`: Metaspace
//! pre-tokenisation ("▁" marks word starts), Viterbi segmentation maximising the summed piece
//! log-probabilities, `</s>` appended.
//!
//! The `Precompiled` normaliser (NFKC-style character map) is not applied: whitespace runs are
//! collapsed, other text is used as it is, which is exact for plain-ASCII prompts.

use std::collections::HashMap;
use std::path::Path;

use serde::Deserialize;

use crate::error::{Error, Result, invalid};

#[derive(Deserialize)]
struct TokenizerJson {
    model: ModelJson,
}

#[derive(Deserialize)]
struct ModelJson {
    #[serde(rename = "type")]
    kind: String,
    unk_id: Option<u32>,
    vocab: Vec<(String, f64)>,
}

#[derive(Debug, Clone)]
pub struct Unigram {
    pieces: HashMap<String, (u32, f64)>,
    max_piece_chars: usize,
    unk: u32,
    unk_score: f64,
    eos: u32,
    pad: u32,
}

const WORD_START: char = '\u{2581}';

impl Unigram {
    pub fn from_json(text: &str) -> Result<Self> {
        let doc: TokenizerJson =
            serde_json::from_str(text).map_err(|e| invalid("tokenizer.json", e.to_string()))?;
        if doc.model.kind != "Unigram" {
            return Err(invalid(
                "tokenizer.json",
                format!("model type {:?}, expected \"Unigram\"", doc.model.kind),
            ));
        }
        let pieces: HashMap<String, (u32, f64)> = doc
            .model
            .vocab
            .iter()
            .enumerate()
            .map(|(i, (p, s))| (p.clone(), (i as u32, *s)))
            .collect();
        let id = |t: &str| {
            pieces
                .get(t)
                .map(|p| p.0)
                .ok_or_else(|| invalid("tokenizer.json", format!("no {t} piece")))
        };
        let min_score = doc.model.vocab.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
        Ok(Self {
            max_piece_chars: pieces.keys().map(|p| p.chars().count()).max().unwrap_or(1),
            unk: doc.model.unk_id.map_or_else(|| id("<unk>"), Ok)?,
            // sentencepiece's penalty for characters no piece covers.
            unk_score: min_score - 10.0,
            eos: id("</s>")?,
            pad: id("<pad>")?,
            pieces,
        })
    }

    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| Error::Io { path: path.to_path_buf(), source })?;
        Self::from_json(&text)
    }

    pub fn pad_id(&self) -> u32 {
        self.pad
    }

    /// Piece ids of `text` followed by `</s>`, truncated to `max_len` (keeping `</s>`).
    pub fn encode(&self, text: &str, max_len: usize) -> Vec<u32> {
        let mut ids = Vec::new();
        for word in text.split_whitespace() {
            ids.extend(self.viterbi(&format!("{WORD_START}{word}")));
        }
        ids.truncate(max_len.max(1) - 1);
        ids.push(self.eos);
        ids
    }

    /// Best segmentation of one word; runs of uncovered characters become one `<unk>`.
    fn viterbi(&self, word: &str) -> Vec<u32> {
        let chars: Vec<char> = word.chars().collect();
        let n = chars.len();
        // best[i]: (score, start of the last piece, its id) of the best segmentation of chars[..i].
        let mut best: Vec<Option<(f64, usize, u32)>> = vec![None; n + 1];
        best[0] = Some((0.0, 0, 0));
        for end in 1..=n {
            for start in end.saturating_sub(self.max_piece_chars)..end {
                let Some((prev, _, _)) = best[start] else {
                    continue;
                };
                let piece: String = chars[start..end].iter().collect();
                let candidate = match self.pieces.get(&piece) {
                    Some(&(id, score)) => Some((prev + score, start, id)),
                    None if end - start == 1 => Some((prev + self.unk_score, start, self.unk)),
                    None => None,
                };
                if let Some(c) = candidate
                    && best[end].is_none_or(|b| c.0 > b.0)
                {
                    best[end] = Some(c);
                }
            }
        }
        let mut ids = Vec::new();
        let mut end = n;
        while end > 0 {
            let (_, start, id) = best[end].expect("every position is reachable through <unk>");
            if !(id == self.unk && ids.last() == Some(&self.unk)) {
                ids.push(id);
            }
            end = start;
        }
        ids.reverse();
        ids
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) const TOKENIZER: &str = r#"{"model": {"type": "Unigram", "unk_id": 2, "vocab": [
        ["<pad>", 0.0], ["</s>", 0.0], ["<unk>", 0.0], ["\u2581", -2.0], ["\u2581pick", -3.0],
        ["\u2581p", -4.0], ["ick", -4.0], ["\u2581up", -3.5], ["\u2581the", -2.5], ["\u2581cup", -4.5],
        ["c", -5.0], ["u", -5.0], ["p", -5.0], ["s", -3.0]]}}"#;

    #[test]
    fn viterbi_prefers_likely_pieces_and_fuses_unknowns() -> Result<()> {
        let t = Unigram::from_json(TOKENIZER)?;
        // "▁pick" (-3) beats "▁p" + "ick" (-8); "cups" = "▁cup" + "s".
        assert_eq!(t.encode("pick  up the\tcups", 64), vec![4, 7, 8, 9, 13, 1]);
        // Unknown characters fuse into one <unk>.
        assert_eq!(t.encode("cxyz", 64), vec![3, 10, 2, 1]);
        assert_eq!(t.encode("pick up the cup", 2), vec![4, 1]);
        assert!(Unigram::from_json(r#"{"model": {"type": "BPE", "vocab": []}}"#).is_err());
        Ok(())
    }
}
