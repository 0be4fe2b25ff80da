//! The sim camera's datagram path in xnavd: chunk decoding and frame reassembly
//! (`xnav_proto::camera::FrameAssembler`), the copy into the loop's frame buffer
//! (`xnavd::depth::sim::fill_frame`), and what the loop does with a new frame: the
//! no-return count and the preprocessing into the network input.
//!
//! Input: a sequence of `[u16 LE length][datagram]`, fed in order (a last one cut short is
//! fed as it is).
#![no_main]

use libfuzzer_sys::fuzz_target;
use xnav_fuzz::datagrams;
use xnav_policy::preprocess::{depth_to_input, DepthFrame};
use xnav_policy::DEPTH_LEN;
use xnav_proto::camera::FrameAssembler;
use xnavd::depth::sim::fill_frame;
use xnavd::depth::NoReturn;
use xnav_logic::ports::FrameBuf;

fuzz_target!(|data: &[u8]| {
    let mut asm = FrameAssembler::new();
    let mut back = FrameBuf::new();
    let mut input = vec![0f32; DEPTH_LEN];
    for (i, d) in datagrams(data).into_iter().enumerate() {
        let Some(h) = asm.push(d) else { continue };
        let px = asm.pixels();
        assert_eq!(px.len(), h.width as usize * h.height as usize);
        if !fill_frame(&h, px, i as u64, &mut back) {
            continue;
        }
        let f = DepthFrame {
            width: back.width,
            height: back.height,
            data: &back.pixels[..back.width * back.height],
            depth_scale_m: back.depth_scale_m,
        };
        let nr = NoReturn::measure(f.width, f.height, f.data);
        assert!((0.0..=1.0).contains(&nr.whole) && (0.0..=1.0).contains(&nr.centre));
        let input: &mut [f32; DEPTH_LEN] = (&mut input[..]).try_into().unwrap();
        if let Ok(nearest) = depth_to_input(&f, 10.0, input) {
            assert!(nearest >= 0.0, "nearest {nearest}");
            assert!(
                input.iter().all(|v| (0.0..=1.0).contains(v)),
                "network input outside 0..1"
            );
        }
    }
});
