//! The one error type of the encoders: every failure names what was wrong and where.

use crate::weights::describe_mismatch;
use std::path::PathBuf;

/// Everything that can go wrong while decoding, preprocessing or encoding an observation or an
/// instruction, or while loading encoder weights, tokenizers and golden files.
#[derive(Debug, thiserror::Error)]
pub enum EncoderError {
    /// The bytes are not a JPEG the decoder can read.
    #[error("cannot decode JPEG ({len} bytes): {reason}")]
    Jpeg {
        /// Length of the rejected byte buffer.
        len: usize,
        /// The decoder's own message.
        reason: String,
    },
    /// An image with impossible dimensions or a pixel buffer of the wrong length.
    #[error("invalid image {width}x{height}: {reason}")]
    InvalidImage {
        /// Claimed width in pixels.
        width: usize,
        /// Claimed height in pixels.
        height: usize,
        /// What does not fit.
        reason: String,
    },
    /// A tensor handed to an encoder has the wrong shape, dtype or values.
    #[error("bad input to {what}: {reason}")]
    BadInput {
        /// The encoder or function that rejected it.
        what: &'static str,
        /// What was wrong.
        reason: String,
    },
    /// A config file or config JSON that cannot be used.
    #[error("bad {what} config: {reason}")]
    Config {
        /// Which config (e.g. `siglip`, `t5`).
        what: &'static str,
        /// What was wrong.
        reason: String,
    },
    /// A weight file does not match the model it is loaded into.
    #[error("weights of {model} do not match:{}", describe_mismatch(.missing, .unexpected, .mismatched))]
    Weights {
        /// The model being loaded (`siglip vision tower`, `t5 encoder`).
        model: &'static str,
        /// Tensors the model needs that the file lacks.
        missing: Vec<String>,
        /// Tensors in the model's namespace that the model does not have.
        unexpected: Vec<String>,
        /// `(name, expected shape, found shape)` of tensors with the wrong shape.
        mismatched: Vec<(String, Vec<usize>, Vec<usize>)>,
    },
    /// A tensor of a weight file that cannot be read.
    #[error(transparent)]
    WeightFile(Box<crate::weights::WeightsError>),
    /// A file that cannot be read or has the wrong layout.
    #[error("{}: {reason}", .path.display())]
    File {
        /// The file.
        path: PathBuf,
        /// What went wrong with it.
        reason: String,
    },
    /// The tokenizer could not be loaded or could not encode a text.
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    /// A precomputed-embedding encoder was asked for an instruction it has no embedding for.
    #[error("no precomputed embedding for instruction {text:?} ({known} instructions known)")]
    UnknownInstruction {
        /// The instruction text asked for.
        text: String,
        /// How many instructions the table holds.
        known: usize,
    },
    /// A golden file lacks a tensor or metadata entry, or holds it in an unexpected form.
    #[error("golden file {}: {reason}", .path.display())]
    Golden {
        /// The golden file.
        path: PathBuf,
        /// What is missing or malformed.
        reason: String,
    },
    /// A tensor operation failed inside an encoder.
    #[error("{context}: {source}")]
    Tensor {
        /// Where it happened (e.g. `siglip forward`).
        context: &'static str,
        /// candle's error.
        #[source]
        source: candle_core::Error,
    },
}

/// Attaches a location to candle errors, so `?` on tensor code yields [`EncoderError::Tensor`].
pub(crate) trait TensorContext<T> {
    fn ctx(self, context: &'static str) -> Result<T, EncoderError>;
}

impl<T> TensorContext<T> for candle_core::Result<T> {
    fn ctx(self, context: &'static str) -> Result<T, EncoderError> {
        self.map_err(|source| EncoderError::Tensor { context, source })
    }
}

/// Reads an encoder's `config.json` (or any text file), naming the file on failure.
pub(crate) fn read_text(path: &std::path::Path) -> Result<String, EncoderError> {
    std::fs::read_to_string(path).map_err(|e| EncoderError::File {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}
