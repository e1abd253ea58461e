//! The T5 tokenizer, as RDT calls it: `AutoTokenizer(model_max_length=1024)` with
//! `padding="longest", truncation=True` and the default special tokens (a trailing `</s>`).
//!
//! It loads a Hugging Face `tokenizer.json` (what `T5TokenizerFast.save_pretrained` writes:
//! Unigram model, precompiled SentencePiece normaliser, Metaspace pre-tokeniser, `$A </s>`
//! template) with the `tokenizers` crate. A bare SentencePiece `spiece.model` is not read; convert
//! it once with `T5TokenizerFast.from_pretrained(dir).save_pretrained(dir)`.

use super::error::EncoderError;
use std::path::Path;
use tokenizers::{Tokenizer, TruncationParams};

/// RDT's `model_max_length` for the T5 tokenizer.
pub const RDT_MAX_TOKENS: usize = 1024;

/// Padded token ids and their 0/1 attention masks, one row per text.
pub type TokenBatch = (Vec<Vec<u32>>, Vec<Vec<u8>>);

/// A T5 tokenizer with RDT's truncation.
pub struct T5Tokenizer {
    // Boxed: a `Tokenizer` is ~1.5 kB and this sits in enum variants.
    inner: Box<Tokenizer>,
    pad_id: u32,
}

impl T5Tokenizer {
    /// Loads `tokenizer.json`; sequences are truncated to `max_tokens` (including `</s>`).
    pub fn from_file(path: &Path, max_tokens: usize) -> Result<Self, EncoderError> {
        let inner = Tokenizer::from_file(path).map_err(|e| EncoderError::File {
            path: path.to_path_buf(),
            reason: format!("not a tokenizer.json: {e}"),
        })?;
        Self::new(inner, max_tokens)
    }

    /// Parses the contents of a `tokenizer.json`.
    pub fn from_bytes(json: &[u8], max_tokens: usize) -> Result<Self, EncoderError> {
        let inner = Tokenizer::from_bytes(json)
            .map_err(|e| EncoderError::Tokenizer(format!("not a tokenizer.json: {e}")))?;
        Self::new(inner, max_tokens)
    }

    fn new(mut inner: Tokenizer, max_tokens: usize) -> Result<Self, EncoderError> {
        if max_tokens == 0 {
            return Err(EncoderError::Tokenizer(
                "max_tokens must be positive".into(),
            ));
        }
        inner
            .with_truncation(Some(TruncationParams {
                max_length: max_tokens,
                ..Default::default()
            }))
            .map_err(|e| {
                EncoderError::Tokenizer(format!("cannot truncate to {max_tokens}: {e}"))
            })?;
        inner.with_padding(None);
        let pad_id = inner.token_to_id("<pad>").unwrap_or(0);
        Ok(Self { inner: Box::new(inner), pad_id })
    }

    /// Token ids of one text, ending in `</s>`.
    pub fn encode(&self, text: &str) -> Result<Vec<u32>, EncoderError> {
        let enc = self
            .inner
            .encode(text, true)
            .map_err(|e| EncoderError::Tokenizer(format!("cannot encode {text:?}: {e}")))?;
        Ok(enc.get_ids().to_vec())
    }

    /// Several texts padded to the longest with `<pad>`, and their 0/1 attention masks.
    pub fn encode_batch(
        &self,
        texts: &[&str],
    ) -> Result<TokenBatch, EncoderError> {
        let rows = texts
            .iter()
            .map(|t| self.encode(t))
            .collect::<Result<Vec<_>, _>>()?;
        let longest = rows.iter().map(Vec::len).max().unwrap_or(0);
        let masks = rows
            .iter()
            .map(|r| (0..longest).map(|i| u8::from(i < r.len())).collect())
            .collect();
        let ids = rows
            .into_iter()
            .map(|mut r| {
                r.resize(longest, self.pad_id);
                r
            })
            .collect();
        Ok((ids, masks))
    }

    /// Vocabulary size including added tokens (the `<extra_id_*>` sentinels).
    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }
}
