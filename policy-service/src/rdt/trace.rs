//! Named intermediate tensors, recorded on request so parity checks can compare each stage
//! (embedders, every block, every sampler step) with the official code's hooks.

use candle_core::Tensor;

/// Recorded intermediates, in the order they were produced.
#[derive(Debug, Default, Clone)]
pub struct Trace {
    entries: Vec<(String, Tensor)>,
}

impl Trace {
    /// An empty trace.
    pub fn new() -> Trace {
        Trace::default()
    }

    /// Adds one tensor under `name`.
    pub fn record(&mut self, name: impl Into<String>, t: &Tensor) {
        self.entries.push((name.into(), t.clone()));
    }

    /// The tensor recorded last under `name`.
    pub fn get(&self, name: &str) -> Option<&Tensor> {
        self.entries
            .iter()
            .rev()
            .find(|(n, _)| n == name)
            .map(|(_, t)| t)
    }

    /// Everything recorded.
    pub fn entries(&self) -> &[(String, Tensor)] {
        &self.entries
    }
}

/// Records into an optional trace without cloning when there is none.
pub(crate) fn record(trace: &mut Option<&mut Trace>, name: impl FnOnce() -> String, t: &Tensor) {
    if let Some(tr) = trace.as_deref_mut() {
        tr.record(name(), t);
    }
}
