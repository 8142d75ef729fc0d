//! The PCAM network (spec §4–§7): residual FKAConv blocks, the six-encoder point matcher with its
//! cross-attention exchanges, and the confidence estimator.

use crate::net::attention::{self, CombinedAttention, MatchMap};
use crate::net::fkaconv::{FkaConv, Neighborhood, Scratch, instance_norm};
use crate::net::gemm::{PackedBf16, Precision, matmul_a_bt, matmul_a_bt_bf16};
use crate::net::weights::Weights;

/// The state-dict layout lives in [`crate::net::state_dict`]; re-exported here for existing
/// callers.
pub use crate::net::state_dict::{CONFIDENCE_CHANNELS, MATCHER_CHANNELS, state_dict_spec};

#[derive(Clone, Debug)]
struct Norm {
    weight: Vec<f32>,
    bias: Vec<f32>,
}

impl Norm {
    fn from_weights(w: &Weights, prefix: &str) -> Self {
        Norm {
            weight: w.tensor(&format!("{prefix}.weight")).data.clone(),
            bias: w.tensor(&format!("{prefix}.bias")).data.clone(),
        }
    }
}

/// `Conv(FKAConv)` followed by an instance norm (spec §3).
#[derive(Clone, Debug)]
struct NormedConv {
    conv: FkaConv,
    norm: Norm,
}

impl NormedConv {
    fn forward(&self, x: &[f32], nb: &Neighborhood, relu: bool, scratch: &mut Scratch) -> Vec<f32> {
        let mut y = self.conv.forward_with(x, nb, scratch);
        instance_norm(
            &mut y,
            self.conv.c_out,
            &self.norm.weight,
            &self.norm.bias,
            relu,
        );
        y
    }
}

/// The 1×1 projection (with bias) and its instance norm, when a block changes width.
#[derive(Clone, Debug)]
struct Projection {
    c_in: usize,
    c_out: usize,
    weight: Vec<f32>,
    /// `weight` packed for the bf16 product, on first use.
    weight_bf16: std::sync::OnceLock<PackedBf16>,
    bias: Vec<f32>,
    norm: Norm,
}

/// Residual block (spec §4).
#[derive(Clone, Debug)]
struct Block {
    enc1: NormedConv,
    enc2: NormedConv,
    projection: Option<Projection>,
}

impl Block {
    fn from_weights(w: &Weights, p: &str, c_in: usize, c: usize) -> Self {
        let conv = |e: &str| NormedConv {
            conv: FkaConv::from_weights(w, &format!("{p}.{e}.network")),
            norm: Norm::from_weights(w, &format!("{p}.{e}.norm")),
        };
        let projection = (c_in != c).then(|| Projection {
            c_in,
            c_out: c,
            weight: w.tensor(&format!("{p}.conv.weight")).data.clone(),
            weight_bf16: std::sync::OnceLock::new(),
            bias: w.tensor(&format!("{p}.conv.bias")).data.clone(),
            norm: Norm::from_weights(w, &format!("{p}.norm")),
        });
        Block {
            enc1: conv("enc1"),
            enc2: conv("enc2"),
            projection,
        }
    }

    fn forward(&self, x: &[f32], nb: &Neighborhood, scratch: &mut Scratch) -> Vec<f32> {
        let skip = match &self.projection {
            Some(p) => {
                let n = x.len() / p.c_in;
                let mut y = vec![0.0f32; n * p.c_out];
                let packed = (scratch.precision == Precision::Bf16).then(|| {
                    p.weight_bf16
                        .get_or_init(|| PackedBf16::new(&p.weight, p.c_out, p.c_in))
                });
                project(&mut y, x, &p.weight, packed, n, p.c_out, p.c_in);
                for row in y.chunks_exact_mut(p.c_out) {
                    for (v, b) in row.iter_mut().zip(&p.bias) {
                        *v += b;
                    }
                }
                instance_norm(&mut y, p.c_out, &p.norm.weight, &p.norm.bias, false);
                y
            }
            None => x.to_vec(),
        };
        let h = self.enc1.forward(&skip, nb, true, scratch);
        let mut h = self.enc2.forward(&h, nb, false, scratch);
        for (o, s) in h.iter_mut().zip(&skip) {
            *o = (*o + s).max(0.0);
        }
        h
    }
}

/// `y (N×C_out) = x (N×C_in) · Wᵀ`, in parallel blocks of points.
fn project(
    y: &mut [f32],
    x: &[f32],
    w: &[f32],
    w_bf16: Option<&PackedBf16>,
    n: usize,
    c_out: usize,
    c_in: usize,
) {
    use rayon::prelude::*;
    const ROWS: usize = 256;
    let _ = n;
    y.par_chunks_mut(ROWS * c_out)
        .zip(x.par_chunks(ROWS * c_in))
        .for_each_init(Vec::new, |pairs, (yb, xb)| {
            let m = xb.len() / c_in;
            match w_bf16 {
                Some(b) => matmul_a_bt_bf16(yb, xb, b, m, pairs),
                None => matmul_a_bt(yb, xb, w, m, c_out, c_in),
            }
        });
}

/// A sequence of residual blocks sharing one neighbourhood.
#[derive(Clone, Debug)]
struct Encoder {
    blocks: Vec<Block>,
    out_channels: usize,
}

impl Encoder {
    fn forward(&self, x: &[f32], nb: &Neighborhood, scratch: &mut Scratch) -> Vec<f32> {
        let mut h = self.blocks[0].forward(x, nb, scratch);
        for b in &self.blocks[1..] {
            h = b.forward(&h, nb, scratch);
        }
        h
    }
}

/// What the matcher computes besides the final matching, for tests and diagnostics.
#[derive(Clone, Debug, Default)]
pub struct Intermediates {
    /// Encoder outputs `E_P` (`N × C_ℓ`) per layer ℓ.
    pub encoded_source: Vec<Vec<f32>>,
    /// Encoder outputs `E_Q` (`M × C_ℓ`) per layer ℓ.
    pub encoded_target: Vec<Vec<f32>>,
    /// Exchanged features `X_P` per layer ℓ < 5.
    pub exchanged_source: Vec<Vec<f32>>,
    /// Exchanged features `X_Q` per layer ℓ < 5.
    pub exchanged_target: Vec<Vec<f32>>,
}

/// Network output for the direction P→Q (the only one used at inference).
#[derive(Clone, Debug)]
pub struct NetworkOutput {
    /// `m_Q(p_i)` for every source point.
    pub matched: Vec<[f32; 3]>,
    /// The confidence `w_P` (sigmoid output, before any threshold or normalisation).
    pub weights: Vec<f32>,
    /// For the sparse map, the matched target index of every source point.
    pub argmax: Option<Vec<u32>>,
}

/// The full PCAM network, eval mode.
#[derive(Clone, Debug)]
pub struct Network {
    encoders: Vec<Encoder>,
    confidence: Encoder,
    confidence_head: FkaConv,
}

impl Network {
    /// The network of validated weights (the matcher's six encoders, the confidence network).
    pub fn from_weights(w: &Weights) -> Self {
        let encoders = MATCHER_CHANNELS
            .iter()
            .enumerate()
            .map(|(l, ch)| Encoder {
                blocks: (0..3)
                    .map(|b| {
                        Block::from_weights(
                            w,
                            &format!("matcher.encoders.{l}.layers.{b}"),
                            ch[b],
                            ch[b + 1],
                        )
                    })
                    .collect(),
                out_channels: ch[3],
            })
            .collect();
        let confidence = Encoder {
            blocks: (0..9)
                .map(|b| {
                    Block::from_weights(
                        w,
                        &format!("confid.encoder1.layers.{b}"),
                        CONFIDENCE_CHANNELS[b],
                        CONFIDENCE_CHANNELS[b + 1],
                    )
                })
                .collect(),
            out_channels: 64,
        };
        Network {
            encoders,
            confidence,
            confidence_head: FkaConv::from_weights(w, "confid.cv4.network"),
        }
    }

    /// Run the matcher: the six encoders and exchanges, returning the combined attention (which
    /// holds only per-point data, never an N×M matrix).
    pub fn match_features(
        &self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        nb_source: &Neighborhood,
        nb_target: &Neighborhood,
        intermediates: Option<&mut Intermediates>,
    ) -> CombinedAttention {
        self.match_features_timed(
            source,
            target,
            nb_source,
            nb_target,
            intermediates,
            Precision::F32,
            &mut |_| {},
        )
    }

    /// [`Network::match_features`], calling `lap` after each encoder (both clouds:
    /// `"encoder N"`) and after each cross-attention with its exchange (`"attention N"`), with
    /// the large products at `precision`. [`Precision::Bf16`] panics where
    /// [`crate::net::gemm::bf16_available`] is false ([`crate::Model::register`] refuses it first).
    pub fn match_features_timed(
        &self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        nb_source: &Neighborhood,
        nb_target: &Neighborhood,
        mut intermediates: Option<&mut Intermediates>,
        precision: Precision,
        lap: &mut dyn FnMut(&'static str),
    ) -> CombinedAttention {
        const ENCODER: [&str; MATCHER_CHANNELS.len()] = [
            "encoder 1",
            "encoder 2",
            "encoder 3",
            "encoder 4",
            "encoder 5",
            "encoder 6",
        ];
        const ATTENTION: [&str; MATCHER_CHANNELS.len()] = [
            "attention 1",
            "attention 2",
            "attention 3",
            "attention 4",
            "attention 5",
            "attention 6",
        ];
        let mut f_p: Vec<f32> = source.iter().flatten().copied().collect();
        let mut f_q: Vec<f32> = target.iter().flatten().copied().collect();
        let mut combined = CombinedAttention::new(source.len(), target.len());
        let last = self.encoders.len() - 1;
        let mut scratch = Scratch::with_precision(precision);
        for (l, enc) in self.encoders.iter().enumerate() {
            let e_p = enc.forward(&f_p, nb_source, &mut scratch);
            // The first encoder sees only the target's coordinates: a neighbourhood shared by
            // the passes of a rotation search computes it once.
            let e_q = if l == 0 {
                nb_target
                    .first_encoding(|| enc.forward(&f_q, nb_target, &mut scratch))
                    .into_owned()
            } else {
                enc.forward(&f_q, nb_target, &mut scratch)
            };
            lap(ENCODER[l]);
            let c = enc.out_channels;
            let want_exchange = l < last;
            let mut layer =
                attention::cross_attention_with(&e_p, &e_q, c, want_exchange, precision);
            combined.push_layer(&mut layer);
            if let Some(out) = intermediates.as_deref_mut() {
                out.encoded_source.push(e_p.clone());
                out.encoded_target.push(e_q.clone());
            }
            if want_exchange {
                let (x_p, x_q) = layer.exchanged.expect("requested exchange");
                f_p = concat_channels(&e_p, &x_p, c);
                f_q = concat_channels(&e_q, &x_q, c);
                if let Some(out) = intermediates.as_deref_mut() {
                    out.exchanged_source.push(x_p);
                    out.exchanged_target.push(x_q);
                }
            }
            lap(ATTENTION[l]);
        }
        combined
    }

    /// The confidence `w_P` of every matched pair (spec §7).
    pub fn confidence(
        &self,
        source: &[[f32; 3]],
        matched: &[[f32; 3]],
        nb_source: &Neighborhood,
    ) -> Vec<f32> {
        self.confidence_with(source, matched, nb_source, Precision::F32)
    }

    /// [`Network::confidence`] at the given precision.
    pub fn confidence_with(
        &self,
        source: &[[f32; 3]],
        matched: &[[f32; 3]],
        nb_source: &Neighborhood,
        precision: Precision,
    ) -> Vec<f32> {
        let input: Vec<f32> = source
            .iter()
            .zip(matched)
            .flat_map(|(p, m)| [p[0], p[1], p[2], m[0], m[1], m[2]])
            .collect();
        let mut scratch = Scratch::with_precision(precision);
        let h = self.confidence.forward(&input, nb_source, &mut scratch);
        let logits = self
            .confidence_head
            .forward_with(&h, nb_source, &mut scratch);
        logits.iter().map(|&x| 1.0 / (1.0 + (-x).exp())).collect()
    }

    /// Matcher, map and confidence: everything of the forward pass but the pose.
    pub fn forward(
        &self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        nb_source: &Neighborhood,
        nb_target: &Neighborhood,
        map: MatchMap,
        intermediates: Option<&mut Intermediates>,
    ) -> NetworkOutput {
        let combined = self.match_features(source, target, nb_source, nb_target, intermediates);
        let (matched, argmax) = combined.matches(target, map);
        let weights = self.confidence(source, &matched, nb_source);
        NetworkOutput {
            matched,
            weights,
            argmax,
        }
    }
}

fn concat_channels(a: &[f32], b: &[f32], c: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(a.len() + b.len());
    for (ra, rb) in a.chunks_exact(c).zip(b.chunks_exact(c)) {
        out.extend_from_slice(ra);
        out.extend_from_slice(rb);
    }
    out
}
