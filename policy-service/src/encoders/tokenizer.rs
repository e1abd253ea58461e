//! The T5 tokenizer, as RDT calls it: `AutoTokenizer(model_max_length=1024)` with
//! `padding="longest", truncation=True` and the default special tokens (a trailing `</s>`).
//!
//! It loads either a Hugging Face `tokenizer.json` (what `T5TokenizerFast.save_pretrained`
//! writes) or the SentencePiece `spiece.model` that `google/t5-v1_1-xxl` ships, which is turned
//! into the same `tokenizers` pipeline `transformers`' `T5Converter` builds (what `AutoTokenizer`
//! does with it): Unigram model over the pieces plus `<extra_id_99..0>`, precompiled normaliser,
//! right strip, runs of spaces to `▁`, Metaspace pre-tokeniser (prepend always, the legacy default),
//! and the `$A </s>` template.

use super::error::EncoderError;
use std::path::Path;
use tokenizers::models::unigram::Unigram;
use tokenizers::normalizers::{Precompiled, Replace, Sequence, Strip};
use tokenizers::pre_tokenizers::metaspace::{Metaspace, PrependScheme};
use tokenizers::processors::template::TemplateProcessing;
use tokenizers::{AddedToken, NormalizerWrapper, Tokenizer, TruncationParams};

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

    /// Builds the tokenizer from a SentencePiece `spiece.model` with `extra_ids` sentinel tokens
    /// (100 for T5).
    pub fn from_spiece_model(
        path: &Path,
        extra_ids: usize,
        max_tokens: usize,
    ) -> Result<Self, EncoderError> {
        let file_err = |reason: String| EncoderError::File {
            path: path.to_path_buf(),
            reason,
        };
        let bytes = std::fs::read(path).map_err(|e| file_err(e.to_string()))?;
        let inner = spiece_to_tokenizer(&bytes, extra_ids)
            .map_err(|reason| file_err(format!("spiece.model: {reason}")))?;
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
        Ok(Self {
            inner: Box::new(inner),
            pad_id,
        })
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
    pub fn encode_batch(&self, texts: &[&str]) -> Result<TokenBatch, EncoderError> {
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

/// The fields of SentencePiece's `ModelProto` the conversion reads (sentencepiece_model.proto).
mod spm {
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct ModelProto {
        #[prost(message, repeated, tag = "1")]
        pub pieces: Vec<Piece>,
        #[prost(message, optional, tag = "2")]
        pub trainer_spec: Option<TrainerSpec>,
        #[prost(message, optional, tag = "3")]
        pub normalizer_spec: Option<NormalizerSpec>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Piece {
        #[prost(string, optional, tag = "1")]
        pub piece: Option<String>,
        #[prost(float, optional, tag = "2")]
        pub score: Option<f32>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TrainerSpec {
        /// 1 = UNIGRAM (the default), 2 = BPE, 3 = WORD, 4 = CHAR.
        #[prost(int32, optional, tag = "3")]
        pub model_type: Option<i32>,
        #[prost(bool, optional, tag = "35")]
        pub byte_fallback: Option<bool>,
        #[prost(int32, optional, tag = "40")]
        pub unk_id: Option<i32>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct NormalizerSpec {
        #[prost(bytes = "vec", optional, tag = "2")]
        pub precompiled_charsmap: Option<Vec<u8>>,
    }
}

/// `transformers`' `T5Converter` (4.41) in Rust.
fn spiece_to_tokenizer(bytes: &[u8], extra_ids: usize) -> Result<Tokenizer, String> {
    use prost::Message;
    let proto =
        spm::ModelProto::decode(bytes).map_err(|e| format!("not a SentencePiece model: {e}"))?;
    let trainer = proto.trainer_spec.clone().unwrap_or_default();
    if trainer.model_type.unwrap_or(1) != 1 {
        return Err(format!(
            "model type {} is not Unigram",
            trainer.model_type.unwrap_or(1)
        ));
    }
    if proto.pieces.is_empty() {
        return Err("no pieces".into());
    }
    let mut vocab: Vec<(String, f64)> = proto
        .pieces
        .iter()
        .map(|p| {
            (
                p.piece.clone().unwrap_or_default(),
                f64::from(p.score.unwrap_or(0.0)),
            )
        })
        .collect();
    vocab.extend(
        (0..extra_ids)
            .rev()
            .map(|i| (format!("<extra_id_{i}>"), 0.0)),
    );
    let unk_id =
        usize::try_from(trainer.unk_id.unwrap_or(0)).map_err(|_| "negative unk_id".to_string())?;
    let id_of = |tok: &str| vocab.iter().position(|(p, _)| p == tok);
    let eos = id_of("</s>").ok_or("no </s> piece")?;
    let specials: Vec<AddedToken> = ["<pad>", "</s>", "<unk>"]
        .into_iter()
        .filter(|t| id_of(t).is_some())
        .map(str::to_string)
        .chain((0..extra_ids).rev().map(|i| format!("<extra_id_{i}>")))
        .map(|t| AddedToken::from(t, true))
        .collect();
    // The converter passes no byte_fallback, so the fast tokenizer has none either.
    let model = Unigram::from(vocab, Some(unk_id), false).map_err(|e| e.to_string())?;
    let mut tok = Tokenizer::new(model);
    let mut norms: Vec<NormalizerWrapper> = Vec::new();
    if let Some(map) = proto
        .normalizer_spec
        .and_then(|n| n.precompiled_charsmap)
        .filter(|m| !m.is_empty())
    {
        norms.push(
            Precompiled::from(&map)
                .map_err(|e| format!("precompiled charsmap: {e}"))?
                .into(),
        );
    }
    norms.push(Strip::new(false, true).into());
    norms.push(
        Replace::new(
            tokenizers::normalizers::replace::ReplacePattern::Regex(" {2,}".into()),
            "▁",
        )
        .map_err(|e| e.to_string())?
        .into(),
    );
    tok.with_normalizer(Some(Sequence::new(norms)))
        .map_err(|e| e.to_string())?;
    tok.with_pre_tokenizer(Some(Metaspace::new('▁', PrependScheme::Always, true)));
    let template = TemplateProcessing::builder()
        .try_single("$A </s>")
        .and_then(|b| b.try_pair("$A </s> $B </s>"))
        .map_err(|e| e.to_string())?
        .special_tokens(vec![("</s>", eos as u32)])
        .build()
        .map_err(|e| e.to_string())?;
    tok.with_post_processor(Some(template));
    tok.add_special_tokens(specials)
        .map_err(|e| e.to_string())?;
    Ok(tok)
}
