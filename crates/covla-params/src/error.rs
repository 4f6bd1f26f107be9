use crate::DType;

/// Everything that can go wrong building, checking or (de)serialising a parameter set.
#[derive(Debug, thiserror::Error)]
pub enum ParamError {
    /// A tensor's element count disagrees with its shape.
    #[error("tensor `{name}`: shape {shape:?} needs {expected} elements, data has {actual}")]
    ShapeMismatch {
        /// Tensor name.
        name: String,
        /// Declared shape.
        shape: Vec<usize>,
        /// Elements the shape implies.
        expected: usize,
        /// Elements present.
        actual: usize,
    },
    /// Two tensors share a name.
    #[error("duplicate tensor name `{0}`")]
    Duplicate(String),
    /// A name was looked up but is not in the set.
    #[error("no tensor named `{0}`")]
    Missing(String),
    /// Two parameter sets that must have the same layout do not.
    #[error("layout mismatch{context}: {details}")]
    Layout {
        /// Where the comparison happened (e.g. " in upload from client 3").
        context: String,
        /// Missing, unexpected and mismatched tensors, listed.
        details: String,
    },
    /// An operation got a dtype it cannot take.
    #[error("tensor `{name}`: expected dtype {expected}, found {actual}")]
    DType {
        /// Tensor name.
        name: String,
        /// Dtype required.
        expected: DType,
        /// Dtype found.
        actual: DType,
    },
    /// A NaN or infinity where finite numbers are required.
    #[error("tensor `{name}` holds a non-finite value ({value}) at flat index {index}")]
    NonFinite {
        /// Tensor name.
        name: String,
        /// Flat element index.
        index: usize,
        /// The offending value.
        value: f64,
    },
    /// Operands of a fused kernel disagree in length.
    #[error("operand length mismatch in `{op}`: {details}")]
    Operands {
        /// Kernel name.
        op: &'static str,
        /// What differed.
        details: String,
    },
    /// A safetensors stream is malformed or hostile.
    #[error("invalid safetensors{}: {reason}", source_hint(.source_name))]
    Format {
        /// File or stream the bytes came from, when known.
        source_name: Option<String>,
        /// What is wrong.
        reason: String,
    },
    /// Reading or writing failed.
    #[error("i/o error{}: {source}", source_hint(.path))]
    Io {
        /// File involved, when known.
        path: Option<String>,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
}

fn source_hint(s: &Option<String>) -> String {
    s.as_ref().map(|s| format!(" in {s}")).unwrap_or_default()
}

impl ParamError {
    pub(crate) fn format(reason: impl Into<String>) -> Self {
        Self::Format { source_name: None, reason: reason.into() }
    }

    /// Attaches a file or stream name to format and i/o errors.
    pub fn in_source(self, name: &str) -> Self {
        match self {
            Self::Format { reason, .. } => Self::Format { source_name: Some(name.into()), reason },
            Self::Io { source, .. } => Self::Io { path: Some(name.into()), source },
            other => other,
        }
    }
}

impl From<std::io::Error> for ParamError {
    fn from(source: std::io::Error) -> Self {
        Self::Io { path: None, source }
    }
}
