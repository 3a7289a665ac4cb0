//! The lowering of ThermalLoc's EfficientNet-B0 backbone: the stem conv, the MBConv blocks
//! (expand and project 1×1 convs as GEMMs, depthwise, squeeze-excite with its gate fused into
//! the project GEMM) and the head conv.

use super::{fold_bn, transpose, Builder, FeatureMap, FusableFront};
use crate::graph::{Arg, TensorId};
use crate::kernels::depthwise::{DepthwiseOp, DepthwiseParams, DepthwiseVariant};
use crate::kernels::mbconv::{MbConvOp, MbConvParams, MbConvShape, MbConvStage, MbConvVariant};
use crate::kernels::squeeze_excite::{SeOp, SeParams, SeStage, MAX_EXCITE_SQUEEZE};
use crate::kernels::stem::{StemOp, StemParams};
use crate::kernels::Act;
use thermalloc_core::model::arch::{axis_pad, STEM_OUT};
use thermalloc_core::model::{ConvBn, EfficientNet, Linear, MbConv};

impl Builder<'_> {
    fn stem(&mut self, net: &EfficientNet, x: FeatureMap) -> FeatureMap {
        let c = &self.model.config;
        let (v, h) = (
            axis_pad(c.padding, x.h, 3, 2),
            axis_pad(c.padding, x.w, 3, 2),
        );
        let (w, b) = fold_bn(&net.stem, c.bn_eps);
        let out = self.act("stem", v.out, h.out, STEM_OUT);
        let p = StemParams {
            batch: 0,
            height: x.h as u32,
            width: x.w as u32,
            out_height: v.out as u32,
            out_width: h.out as u32,
            stride: 2,
            pad_top: v.before as u32,
            pad_left: h.before as u32,
        };
        let w = self.weight("stem.weight", StemOp::layout_weight(&w));
        let b = self.weight("stem.bias", b);
        self.graph.push(
            "stem",
            StemOp { p, act: Act::Silu },
            vec![Arg::Tensor(x.id), w, b, Arg::Tensor(out.id)],
        );
        out
    }

    fn mbconv(&mut self, net: &EfficientNet, i: usize, x: FeatureMap) -> FeatureMap {
        let blk = &net.blocks[i];
        let s = &blk.spec;
        let c = &self.model.config;
        let name = format!("block{i}");
        let (v, h) = (
            axis_pad(c.padding, x.h, s.kernel, s.stride),
            axis_pad(c.padding, x.w, s.kernel, s.stride),
        );
        let fused = MbConvShape::new(
            MbConvParams {
                batch: 0,
                height: x.h as u32,
                width: x.w as u32,
                in_channels: x.c as u32,
                channels: s.expanded as u32,
                out_height: v.out as u32,
                out_width: h.out as u32,
                pad_top: v.before as u32,
                pad_left: h.before as u32,
                ..Default::default()
            },
            s.kernel as u32,
            s.stride as u32,
        );
        let se = SeParams {
            batch: 0,
            pixels: (v.out * h.out) as u32,
            channels: s.expanded as u32,
            squeeze: s.squeeze as u32,
        };
        if blk.expand.is_some() && fused.fits() {
            self.fronts.push(FusableFront {
                index: i,
                block: name.clone(),
                op: MbConvOp {
                    shape: fused,
                    stage: MbConvStage::Front(MbConvVariant::for_policy(
                        self.policy.workgroup_tiles,
                    )),
                },
            });
        }
        let (d, pooled) = match &blk.expand {
            Some(cb) if self.policy.fuses_mbconv(&fused, i) => {
                self.fused_front(&name, blk, cb, x, fused)
            }
            expand => {
                let e = match expand {
                    Some(cb) => {
                        self.conv1x1(&format!("{name}.expand"), x, cb, Act::Silu, None, None)
                    }
                    None => x,
                };
                let d = self.depthwise(&name, blk, e, fused.depthwise_params());
                let pooled = self.graph.tensor(format!("{name}.se.pooled"), s.expanded);
                self.graph.push(
                    format!("{name}.se.mean"),
                    SeOp {
                        p: se,
                        stage: match self.policy.workgroup_tiles {
                            true => SeStage::MeanTiled,
                            false => SeStage::Mean,
                        },
                    },
                    vec![Arg::Tensor(d.id), Arg::Tensor(pooled)],
                );
                (d, pooled)
            }
        };
        let gate = self.graph.tensor(format!("{name}.se.gate"), s.expanded);
        // SE layers keep PyTorch's [out, in] layout: their kernels index it so.
        let mut weights = |layer: &str, l: &Linear| {
            let label = format!("{name}.se.{layer}");
            let w = self.weight(&format!("{label}.weight"), l.weight.clone());
            let bias = l.bias.clone().unwrap_or_default();
            (w, self.weight(&format!("{label}.bias"), bias))
        };
        let (w1, b1) = weights("reduce", &blk.se_reduce);
        let (w2, b2) = weights("expand", &blk.se_expand);
        let g = &mut self.graph;
        if self.policy.fuse && se.squeeze <= MAX_EXCITE_SQUEEZE {
            g.push(
                format!("{name}.se.excite"),
                SeOp {
                    p: se,
                    stage: SeStage::Excite,
                },
                vec![Arg::Tensor(pooled), w1, b1, w2, b2, Arg::Tensor(gate)],
            );
        } else {
            let hidden = g.tensor(format!("{name}.se.hidden"), s.squeeze);
            g.push(
                format!("{name}.se.reduce"),
                SeOp {
                    p: se,
                    stage: SeStage::Reduce,
                },
                vec![Arg::Tensor(pooled), w1, b1, Arg::Tensor(hidden)],
            );
            g.push(
                format!("{name}.se.expand"),
                SeOp {
                    p: se,
                    stage: SeStage::Expand,
                },
                vec![Arg::Tensor(hidden), w2, b2, Arg::Tensor(gate)],
            );
        }
        let residual = s.has_residual().then_some(x);
        self.conv1x1(
            &format!("{name}.project"),
            d,
            &blk.project,
            Act::None,
            Some(gate),
            residual,
        )
    }

    /// The depthwise conv of an MBConv block (folded BN, SiLU) on its expanded input `e`.
    fn depthwise(
        &mut self,
        name: &str,
        blk: &MbConv,
        e: FeatureMap,
        p: DepthwiseParams,
    ) -> FeatureMap {
        let s = &blk.spec;
        let (oh, ow) = (p.out_height as usize, p.out_width as usize);
        let d = self.act(&format!("{name}.depthwise"), oh, ow, s.expanded);
        let (w, b) = fold_bn(&blk.depthwise, self.model.config.bn_eps);
        let w = self.weight(
            &format!("{name}.depthwise.weight"),
            DepthwiseOp::layout_weight(&w, s.expanded, s.kernel),
        );
        let b = self.weight(&format!("{name}.depthwise.bias"), b);
        self.graph.push(
            format!("{name}.depthwise"),
            DepthwiseOp {
                p,
                act: Act::Silu,
                variant: DepthwiseVariant::choose(&p, self.policy),
            },
            vec![Arg::Tensor(e.id), w, b, Arg::Tensor(d.id)],
        );
        d
    }

    /// Expand, depthwise and the SE mean as the fused kernel and its pool: the depthwise
    /// output and the pooled means, with no expanded tensor in the graph.
    fn fused_front(
        &mut self,
        name: &str,
        blk: &MbConv,
        expand: &ConvBn,
        x: FeatureMap,
        shape: MbConvShape,
    ) -> (FeatureMap, TensorId) {
        let s = &blk.spec;
        let eps = self.model.config.bn_eps;
        let (ew, eb) = fold_bn(expand, eps);
        let (dw, db) = fold_bn(&blk.depthwise, eps);
        let p = &shape.p;
        let d = self.act(
            &format!("{name}.depthwise"),
            p.out_height as usize,
            p.out_width as usize,
            s.expanded,
        );
        let ew = self.weight(
            &format!("{name}.expand.weight"),
            transpose(&ew, s.expanded, x.c),
        );
        let eb = self.weight(&format!("{name}.expand.bias"), eb);
        let dw = self.weight(
            &format!("{name}.depthwise.weight"),
            DepthwiseOp::layout_weight(&dw, s.expanded, s.kernel),
        );
        let db = self.weight(&format!("{name}.depthwise.bias"), db);
        let g = &mut self.graph;
        let sums = g.always_f32_tensor(format!("{name}.se.sums"), shape.sums_per_image());
        let pooled = g.tensor(format!("{name}.se.pooled"), s.expanded);
        let variant = MbConvVariant::for_policy(self.policy.workgroup_tiles);
        g.push(
            format!("{name}.mbconv"),
            MbConvOp {
                shape,
                stage: MbConvStage::Front(variant),
            },
            vec![
                Arg::Tensor(x.id),
                ew,
                eb,
                dw,
                db,
                Arg::Tensor(sums),
                Arg::Tensor(d.id),
            ],
        );
        g.push(
            format!("{name}.se.mean"),
            MbConvOp {
                shape,
                stage: MbConvStage::Pool,
            },
            vec![Arg::Tensor(sums), Arg::Tensor(pooled)],
        );
        (d, pooled)
    }

    pub(super) fn efficientnet(&mut self, net: &EfficientNet, input: FeatureMap) -> FeatureMap {
        let mut x = self.stem(net, input);
        for i in 0..net.blocks.len() {
            x = self.mbconv(net, i, x);
        }
        self.conv1x1("head", x, &net.head, Act::Silu, None, None)
    }
}
