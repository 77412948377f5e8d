//! A minimal GGUF v3 writer (metadata of the types the reader knows, tensors of any ggml type
//! with finite-valued data), for the loader's error tests and the fuzzer's seeds.
#![allow(dead_code)]

pub struct GgufWriter {
    kv: Vec<u8>,
    n_kv: u64,
    infos: Vec<u8>,
    data: Vec<u8>,
    n_tensors: u64,
}

fn gstr(out: &mut Vec<u8>, s: &str) {
    out.extend((s.len() as u64).to_le_bytes());
    out.extend(s.as_bytes());
}

impl GgufWriter {
    pub fn new() -> Self {
        GgufWriter {
            kv: Vec::new(),
            n_kv: 0,
            infos: Vec::new(),
            data: Vec::new(),
            n_tensors: 0,
        }
    }
    fn key(&mut self, k: &str, ty: u32) -> &mut Self {
        gstr(&mut self.kv, k);
        self.kv.extend(ty.to_le_bytes());
        self.n_kv += 1;
        self
    }
    pub fn string(&mut self, k: &str, v: &str) -> &mut Self {
        self.key(k, 8);
        gstr(&mut self.kv, v);
        self
    }
    pub fn u32(&mut self, k: &str, v: u32) -> &mut Self {
        self.key(k, 4);
        self.kv.extend(v.to_le_bytes());
        self
    }
    pub fn f32(&mut self, k: &str, v: f32) -> &mut Self {
        self.key(k, 6);
        self.kv.extend(v.to_le_bytes());
        self
    }
    pub fn bool(&mut self, k: &str, v: bool) -> &mut Self {
        self.key(k, 7);
        self.kv.push(v as u8);
        self
    }
    pub fn strings(&mut self, k: &str, v: &[impl AsRef<str>]) -> &mut Self {
        self.key(k, 9);
        self.kv.extend(8u32.to_le_bytes());
        self.kv.extend((v.len() as u64).to_le_bytes());
        for s in v {
            gstr(&mut self.kv, s.as_ref());
        }
        self
    }
    pub fn i32s(&mut self, k: &str, v: &[i32]) -> &mut Self {
        self.key(k, 9);
        self.kv.extend(5u32.to_le_bytes());
        self.kv.extend((v.len() as u64).to_le_bytes());
        for x in v {
            self.kv.extend(x.to_le_bytes());
        }
        self
    }
    /// A tensor of ggml type `ty` with `bytes` of data; dims innermost first.
    pub fn tensor(&mut self, name: &str, dims: &[u64], ty: u32, bytes: usize) -> &mut Self {
        gstr(&mut self.infos, name);
        self.infos.extend((dims.len() as u32).to_le_bytes());
        for d in dims {
            self.infos.extend(d.to_le_bytes());
        }
        self.infos.extend(ty.to_le_bytes());
        self.infos.extend((self.data.len() as u64).to_le_bytes());
        let start = self.data.len();
        // Values that dequantize to finite numbers (f16/bf16 of small magnitudes).
        self.data
            .extend((0..bytes).map(|i| if i % 2 == 1 { 0x3c } else { (i * 7) as u8 }));
        self.data.resize(start + bytes.div_ceil(32) * 32, 0);
        self.n_tensors += 1;
        self
    }
    pub fn bytes(&self) -> Vec<u8> {
        let mut b = b"GGUF".to_vec();
        b.extend(3u32.to_le_bytes());
        b.extend(self.n_tensors.to_le_bytes());
        b.extend(self.n_kv.to_le_bytes());
        b.extend(&self.kv);
        b.extend(&self.infos);
        b.resize(b.len().div_ceil(32) * 32, 0);
        b.extend(&self.data);
        b
    }
}
