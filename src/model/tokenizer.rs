//! Text to token ids: a `tokenizers::Tokenizer` from a tokenizer.json, or built from GGUF
//! metadata (tokenizer.ggml.model = gpt2: byte-level BPE from tokens and merges; control
//! tokens become special added tokens), plus bos/eos/add_bos and the ChatML chat template.
use std::path::Path;

use tokenizers::decoders::byte_level::ByteLevel as ByteLevelDecoder;
use tokenizers::models::bpe::BPE;
use tokenizers::pre_tokenizers::byte_level::ByteLevel;
use tokenizers::pre_tokenizers::digits::Digits;
use tokenizers::pre_tokenizers::sequence::Sequence;
use tokenizers::{AddedToken, PreTokenizerWrapper, Tokenizer};

use crate::model::error::{ModelError, ModelResult};
use crate::model::loaders::gguf::GgufFile;

pub struct TextTokenizer {
    pub inner: Tokenizer,
    pub bos: Option<u32>,
    pub eos: Vec<u32>,
    /// Prepend bos when encoding a prompt (GGUF tokenizer.ggml.add_bos_token).
    pub add_bos: bool,
    /// The system message the model's chat template inserts when none is given.
    pub default_system: Option<String>,
}

fn tok_err(e: impl std::fmt::Display) -> ModelError {
    ModelError::Tokenizer(e.to_string())
}

/// GGUF token types (llama.cpp's `llama_token_type`): 3 = control, 4 = user defined.
const TOKEN_CONTROL: i64 = 3;
const TOKEN_USER_DEFINED: i64 = 4;

impl TextTokenizer {
    pub fn from_file(
        path: &Path,
        bos: Option<u32>,
        eos: Vec<u32>,
        add_bos: bool,
    ) -> ModelResult<TextTokenizer> {
        let inner = Tokenizer::from_file(path)
            .map_err(|e| ModelError::Tokenizer(format!("{}: {e}", path.display())))?;
        Ok(TextTokenizer {
            inner,
            bos,
            eos,
            add_bos,
            default_system: None,
        })
    }

    pub fn from_gguf(f: &GgufFile) -> ModelResult<TextTokenizer> {
        let model = f.get_str("tokenizer.ggml.model")?;
        if model != "gpt2" {
            return Err(ModelError::Metadata {
                path: f.path.clone(),
                key: "tokenizer.ggml.model".into(),
                message: format!(
                    "{model:?}: only byte-level BPE (gpt2) tokenizers are built from GGUF here"
                ),
            });
        }
        let tokens = f.get_strings("tokenizer.ggml.tokens")?;
        let merges = f.get_strings("tokenizer.ggml.merges")?;
        let types: Vec<i64> = f
            .get("tokenizer.ggml.token_type")
            .and_then(|v| v.as_array())
            .map(|a| a.iter().map(|v| v.as_i64().unwrap_or(1)).collect())
            .unwrap_or_default();
        let vocab: tokenizers::models::bpe::Vocab = tokens
            .iter()
            .enumerate()
            .map(|(i, t)| (t.to_string(), i as u32))
            .collect();
        let merges: Vec<(String, String)> = merges
            .iter()
            .map(|m| {
                let (a, b) = m.split_once(' ').ok_or_else(|| ModelError::Metadata {
                    path: f.path.clone(),
                    key: "tokenizer.ggml.merges".into(),
                    message: format!("merge {m:?} is not two tokens separated by a space"),
                })?;
                Ok((a.to_string(), b.to_string()))
            })
            .collect::<ModelResult<_>>()?;
        let bpe = BPE::builder()
            .vocab_and_merges(vocab, merges)
            .build()
            .map_err(|e| ModelError::Metadata {
                path: f.path.clone(),
                key: "tokenizer.ggml.merges".into(),
                message: format!("{e} (a merge names a token that tokenizer.ggml.tokens lacks)"),
            })?;
        let mut inner = Tokenizer::new(bpe);
        // llama.cpp's "smollm"/"gpt2" pre-tokenizers: digits one by one (smollm), then GPT-2's regex.
        let pre = f.get_str("tokenizer.ggml.pre").unwrap_or("gpt2");
        let byte_level = ByteLevel::new(false, true, true);
        if matches!(pre, "smollm" | "llama3" | "llama-bpe") {
            inner.with_pre_tokenizer(Some(Sequence::new(vec![
                PreTokenizerWrapper::Digits(Digits::new(true)),
                PreTokenizerWrapper::ByteLevel(byte_level),
            ])));
        } else {
            inner.with_pre_tokenizer(Some(byte_level));
        }
        inner.with_decoder(Some(ByteLevelDecoder::default()));
        let special: Vec<AddedToken> = tokens
            .iter()
            .zip(types.iter().chain(std::iter::repeat(&1)))
            .filter(|(_, &ty)| ty == TOKEN_CONTROL || ty == TOKEN_USER_DEFINED)
            .map(|(t, _)| AddedToken::from(t.to_string(), true))
            .collect();
        inner.add_special_tokens(&special);
        let id = |k: &str| f.get_u64(k).ok().map(|v| v as u32);
        let default_system = f.get_str("tokenizer.chat_template").ok().and_then(|t| {
            let start = t.find("<|im_start|>system\n")? + "<|im_start|>system\n".len();
            let len = t[start..].find("<|im_end|>")?;
            Some(t[start..start + len].to_string())
        });
        Ok(TextTokenizer {
            inner,
            bos: id("tokenizer.ggml.bos_token_id"),
            eos: id("tokenizer.ggml.eos_token_id").into_iter().collect(),
            add_bos: f
                .get("tokenizer.ggml.add_bos_token")
                .and_then(|v| v.as_bool())
                .unwrap_or(false),
            default_system,
        })
    }

    /// Token ids of `text` (special tokens such as `<|im_start|>` recognised), with bos first
    /// when the model asks for it.
    pub fn encode(&self, text: &str) -> ModelResult<Vec<u32>> {
        let enc = self.inner.encode(text, false).map_err(tok_err)?;
        let mut ids = Vec::with_capacity(enc.len() + 1);
        if self.add_bos {
            ids.extend(self.bos);
        }
        ids.extend_from_slice(enc.get_ids());
        Ok(ids)
    }

    /// Ids of `text` alone, never with BOS: a piece of a prompt that is fed after its start.
    pub fn encode_piece(&self, text: &str) -> ModelResult<Vec<u32>> {
        Ok(self
            .inner
            .encode(text, false)
            .map_err(tok_err)?
            .get_ids()
            .to_vec())
    }

    /// Text of `ids`, special tokens left out.
    pub fn decode(&self, ids: &[u32]) -> ModelResult<String> {
        self.inner.decode(ids, true).map_err(tok_err)
    }

    /// ChatML (SmolLM2's template): `<|im_start|>role\ncontent<|im_end|>\n` per message, the
    /// template's default system message first when none is given, then the assistant header.
    pub fn chat_prompt(&self, messages: &[(&str, &str)]) -> String {
        let mut s = String::new();
        if messages.first().is_none_or(|(r, _)| *r != "system") {
            if let Some(sys) = &self.default_system {
                s.push_str(&format!("<|im_start|>system\n{sys}<|im_end|>\n"));
            }
        }
        for (role, content) in messages {
            s.push_str(&format!("<|im_start|>{role}\n{content}<|im_end|>\n"));
        }
        s.push_str("<|im_start|>assistant\n");
        s
    }
}
