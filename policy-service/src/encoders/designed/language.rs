//! A designed T5 encoder for the sim's instructions: every output token holds, in its own
//! channel per word, which of the task words ([`WORD_GROUPS`]) the instruction contains, so a
//! policy reads the named colour, arm and action as plainly as the designed towers give it the
//! cube's colour and place. A frozen random encoder behind a character tokenizer buries them.
//!
//! It is the T5 v1.1 architecture (gated GELU, RMS norms, shared relative position bias) on a
//! character tokenizer, computing in its own layers:
//! - the embedding: each letter's one-hot (either case), and an anchor channel of [`ANCHOR`] in
//!   every token that fixes every RMS norm's scale (so the encoder needs f32);
//! - layer 0's attention: head 0 copies the previous character's letter in (a relative bias
//!   that picks distance -1), head 1 the next one's;
//! - layer 0's MLP: a word is found where its first three letters stand, one per channel;
//! - layer 1's attention: per word group, a head whose query is constant and whose keys are that
//!   group's word channels, so every token takes the group's words (0 where none is named; the
//!   share of each where several are, like both arms in the handover);
//! - the final norm keeps those outputs only.

use super::super::error::EncoderError;
use super::super::t5::{expected_weights, T5Config};
use super::super::tokenizer::T5Tokenizer;
use super::Params;
use candle_core::Tensor;

/// The words the encoder reports, in groups of which an instruction names one: colour, arm,
/// action. Each is found by its first three letters.
pub const WORD_GROUPS: [&[&str]; 3] = [
    &["red", "green", "blue"],
    &["left", "right"],
    &["lift", "hand"],
];

/// The anchor channel's value: large beside the letter channels (at most 1 each), so every
/// RMS norm divides by about `ANCHOR / sqrt(d_model)`.
pub const ANCHOR: f32 = 100.0;

const LETTERS: usize = 26;
/// Relative-bias and attention-score gains: large enough that softmax picks one position.
const PICK: f32 = 50.0;
const GROUP_SCORE: f32 = 200.0;
/// Gain of the word detector's GELU input: a full match gives `gelu(DETECT / 2)`, a two-letter
/// one `gelu(-DETECT / 2)`, zero to 1e-10.
const DETECT: f32 = 20.0;
/// The layer-1 head that serves each word group (heads 0 and 1 carry layer 0's position picks,
/// which the group score outweighs).
const GROUP_HEADS: [usize; 3] = [2, 3, 0];

/// Where the encoder keeps each quantity in a token.
struct Channels;

impl Channels {
    const ANCHOR: usize = 0;
    const SELF: usize = 1;
    const PREV: usize = Self::SELF + LETTERS;
    const NEXT: usize = Self::PREV + LETTERS;
    const FOUND: usize = Self::NEXT + LETTERS;

    fn words() -> impl Iterator<Item = &'static str> {
        WORD_GROUPS.iter().flat_map(|g| g.iter().copied())
    }

    fn word_count() -> usize {
        Self::words().count()
    }

    /// The output channel of word `i` (in [`WORD_GROUPS`] order).
    fn output(i: usize) -> usize {
        Self::FOUND + Self::word_count() + i
    }

    fn end() -> usize {
        Self::output(Self::word_count())
    }
}

/// Each word of [`WORD_GROUPS`] with the output channel that holds it.
pub fn word_channels() -> Vec<(&'static str, usize)> {
    Channels::words()
        .enumerate()
        .map(|(i, w)| (w, Channels::output(i)))
        .collect()
}

fn letter(c: char) -> Option<usize> {
    c.is_ascii_alphabetic()
        .then(|| (c.to_ascii_lowercase() as u8 - b'a') as usize)
}

/// The encoder's weights for `cfg` (at least [`WORD_GROUPS`]' outputs wide, 4 heads of 26, 2
/// layers) behind `tokenizer`, whose single-character tokens the embedding reads.
pub fn instruction_word_weights(
    cfg: &T5Config,
    tokenizer: &T5Tokenizer,
) -> Result<Vec<(String, Tensor)>, EncoderError> {
    let unfit = |reason: String| EncoderError::Config {
        what: "designed instruction encoder",
        reason,
    };
    let (d, dk) = (cfg.d_model, cfg.d_kv);
    if d < Channels::end()
        || cfg.num_heads < 4
        || dk < LETTERS
        || cfg.num_layers < 2
        || cfg.relative_attention_num_buckets < 8
        || !cfg.feed_forward_proj.starts_with("gated")
        || cfg.d_ff < Channels::word_count()
    {
        return Err(unfit(format!(
            "needs d_model >= {}, 4 heads of d_kv >= {LETTERS}, 2 layers, 8 relative buckets and a gated feed-forward of {} units; got {cfg:?}",
            Channels::end(),
            Channels::word_count()
        )));
    }
    let mut p = Params::zeros(expected_weights(cfg));
    let scale = (d as f32).sqrt();

    // Embedding: the anchor everywhere, each letter's one-hot (both cases).
    for id in 0..cfg.vocab_size {
        p.add("shared.weight", id, Channels::ANCHOR, ANCHOR);
    }
    for c in ('a'..='z').chain('A'..='Z') {
        let ids = tokenizer.encode(&c.to_string())?;
        let id = match ids.as_slice() {
            [id, _eos] if (*id as usize) < cfg.vocab_size => *id as usize,
            _ => return Err(unfit(format!("{c:?} is not one token of the vocabulary"))),
        };
        p.add(
            "shared.weight",
            id,
            Channels::SELF + letter(c).unwrap_or(0),
            1.0,
        );
    }

    // Every norm maps the anchor to 1 and the other channels to themselves.
    for (name, _, data) in &mut p.0 {
        if name.ends_with("layer_norm.weight") && !name.contains("final") {
            data.fill(ANCHOR / scale);
            data[Channels::ANCHOR] = 1.0 / scale;
        }
    }

    // Relative bias (shared by both layers): head 0 picks distance -1, head 1 distance +1.
    let bias = "block.0.layer.0.SelfAttention.relative_attention_bias.weight";
    let half = cfg.relative_attention_num_buckets / 2;
    p.add(bias, 1, 0, PICK);
    p.add(bias, half + 1, 1, PICK);

    // Layer 0: copy the neighbours' letters in, then find each word by its first three letters.
    let l0 = "block.0.layer.";
    for j in 0..LETTERS {
        p.add(
            &format!("{l0}0.SelfAttention.v.weight"),
            j,
            Channels::SELF + j,
            1.0,
        );
        p.add(
            &format!("{l0}0.SelfAttention.o.weight"),
            Channels::PREV + j,
            j,
            1.0,
        );
        p.add(
            &format!("{l0}0.SelfAttention.v.weight"),
            dk + j,
            Channels::SELF + j,
            1.0,
        );
        p.add(
            &format!("{l0}0.SelfAttention.o.weight"),
            Channels::NEXT + j,
            dk + j,
            1.0,
        );
    }
    for (i, word) in Channels::words().enumerate() {
        let l: Vec<usize> = word.chars().filter_map(letter).collect();
        let [a, b, c] = l[..3] else {
            return Err(unfit(format!("{word:?} has fewer than three letters")));
        };
        let wi = format!("{l0}1.DenseReluDense.wi_0.weight");
        p.add(&wi, i, Channels::PREV + a, DETECT);
        p.add(&wi, i, Channels::SELF + b, DETECT);
        p.add(&wi, i, Channels::NEXT + c, DETECT);
        p.add(&wi, i, Channels::ANCHOR, -2.5 * DETECT);
        p.add(
            &format!("{l0}1.DenseReluDense.wi_1.weight"),
            i,
            Channels::ANCHOR,
            1.0,
        );
        p.add(
            &format!("{l0}1.DenseReluDense.wo.weight"),
            Channels::FOUND + i,
            i,
            2.0 / DETECT,
        );
    }

    // Layer 1: one head per group gathers that group's words into every token.
    let l1 = "block.1.layer.0.SelfAttention.";
    let mut i = 0;
    for (group, head) in WORD_GROUPS.iter().zip(GROUP_HEADS) {
        let at = head * dk;
        p.add(&format!("{l1}q.weight"), at, Channels::ANCHOR, GROUP_SCORE);
        for (g, _) in group.iter().enumerate() {
            p.add(&format!("{l1}k.weight"), at, Channels::FOUND + i, 1.0);
            p.add(&format!("{l1}v.weight"), at + g, Channels::FOUND + i, 1.0);
            p.add(&format!("{l1}o.weight"), Channels::output(i), at + g, 1.0);
            i += 1;
        }
    }

    // The final norm keeps the outputs.
    let (fin, _) = p.get("final_layer_norm.weight");
    for i in 0..Channels::word_count() {
        fin[Channels::output(i)] = ANCHOR / scale;
    }
    p.into_tensors("designed instruction encoder")
}

#[cfg(test)]
mod tests {
    use super::super::tests::through_a_file;
    use super::*;
    use crate::encoders::T5Encoder;
    use crate::serve::small;
    use candle_core::{DType, Device};

    /// Every instruction of the sim, typed in any case, gives every token the words it names
    /// (shares where a group is named twice), and the empty instruction gives nothing.
    #[test]
    fn every_token_states_the_named_words() {
        let (cfg, tok) = (small::t5_config(), small::tokenizer().unwrap());
        let tensors = instruction_word_weights(&cfg, &tok).unwrap();
        let t5 = through_a_file(&tensors, "words", |w| {
            T5Encoder::load(&cfg, w, "", &Device::Cpu, DType::F32).unwrap()
        });
        let channels = word_channels();
        let cases: [(&str, &[(&str, f32)]); 5] = [
            (
                "lift the red cube with the left arm",
                &[("red", 1.0), ("left", 1.0), ("lift", 1.0)],
            ),
            (
                "Lift the GREEN cube with the right arm.",
                &[("green", 1.0), ("right", 1.0), ("lift", 1.0)],
            ),
            (
                "lift the blue cube with the right arm",
                &[("blue", 1.0), ("right", 1.0), ("lift", 1.0)],
            ),
            (
                "pick up the red cube with the right arm and hand it to the left arm",
                &[("red", 1.0), ("right", 0.5), ("left", 0.5), ("hand", 1.0)],
            ),
            ("", &[]),
        ];
        for (text, named) in cases {
            let (ids, mask) = tok.encode_batch(&[text]).unwrap();
            let out = t5.forward(&ids, Some(&mask)).unwrap();
            let rows: Vec<Vec<f32>> = out.squeeze(0).unwrap().to_vec2().unwrap();
            for (t, row) in rows.iter().enumerate() {
                for &(word, ch) in &channels {
                    let want = named.iter().find(|(w, _)| *w == word).map_or(0.0, |n| n.1);
                    assert!(
                        (row[ch] - want).abs() < 0.01,
                        "{text:?} token {t}: {word} is {} not {want}",
                        row[ch]
                    );
                }
                let other = row
                    .iter()
                    .enumerate()
                    .filter(|(c, _)| !channels.iter().any(|(_, ch)| ch == c))
                    .map(|(_, v)| v.abs())
                    .fold(0f32, f32::max);
                assert!(
                    other < 1e-6,
                    "{text:?} token {t}: a non-word channel is {other}"
                );
            }
        }
    }
}
