// Angle range reduction shared by the RoPE kernels (rope.wgsl, qmatmul.wgsl's
// qkv_rope_scatter); launchers paste this file where a shader names the ROPE_ANGLE placeholder.
const INV_TWO_PI: f32 = 0.15915494309189535;
// 2π split Cody-Waite style: k * TWO_PI_HI is exact for k < 2^16 (8 significant bits).
const TWO_PI_HI: f32 = 6.28125;
const TWO_PI_LO: f32 = 0.0019353071795864769;

// Reduce to about [-π, π] before sin/cos: Vulkan only bounds their error on that range.
fn reduce_angle(a: f32) -> f32 {
    let k = round(a * INV_TWO_PI);
    return (a - k * TWO_PI_HI) - k * TWO_PI_LO;
}
