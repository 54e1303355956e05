//! Image augmentation of the learner's batches: DrQ's random shift (Kostrikov et al. 2020,
//! Yarats et al. 2021), which moves each frame of a sampled batch by a few pixels so that the
//! encoders learn features that do not hinge on where exactly an obstacle falls in the image.
//! Only training batches are shifted; acting and evaluation see the camera's frames as they are.

use rand::Rng;
use sim::{DEPTH_HEIGHT, DEPTH_WIDTH};

/// Moves each frame of `frames` (row-major `DEPTH_HEIGHT × DEPTH_WIDTH` u8 frames, one after
/// another) by its own offset (dx, dy), each uniform in `-pad..=pad`: pixel (x, y) takes the
/// value at (x + dx, y + dy), clamped to the frame, so the edge rows and columns repeat (DrQ pads
/// by replication and crops back; the same values).
pub fn random_shift(frames: &mut [u8], pad: usize, rng: &mut impl Rng) {
    if pad == 0 {
        return;
    }
    let (h, w) = (DEPTH_HEIGHT as i64, DEPTH_WIDTH as i64);
    let mut scratch = vec![0u8; DEPTH_HEIGHT * DEPTH_WIDTH];
    let p = pad as i64;
    for frame in frames.chunks_exact_mut(DEPTH_HEIGHT * DEPTH_WIDTH) {
        let (dx, dy) = (rng.gen_range(-p..=p), rng.gen_range(-p..=p));
        shift(frame, &mut scratch, dx, dy, h, w);
        frame.copy_from_slice(&scratch);
    }
}

fn shift(frame: &[u8], out: &mut [u8], dx: i64, dy: i64, h: i64, w: i64) {
    for y in 0..h {
        let source_row = (y + dy).clamp(0, h - 1) * w;
        for x in 0..w {
            out[(y * w + x) as usize] = frame[(source_row + (x + dx).clamp(0, w - 1)) as usize];
        }
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;

    /// A frame whose pixel encodes its position.
    fn frame() -> Vec<u8> {
        (0..DEPTH_HEIGHT * DEPTH_WIDTH).map(|i| ((i / DEPTH_WIDTH) * 2 + (i % DEPTH_WIDTH)) as u8).collect()
    }

    /// A shift by (dx, dy) reads each pixel from (x + dx, y + dy), edges repeated; pad 0 is the
    /// identity; every frame of a batch draws its own offset within ±pad.
    #[test]
    fn frames_move_by_at_most_pad_with_edges_repeated() {
        let f = frame();
        let (h, w) = (DEPTH_HEIGHT as i64, DEPTH_WIDTH as i64);
        let mut out = vec![0u8; f.len()];
        shift(&f, &mut out, 3, -2, h, w);
        let at = |v: &[u8], x: usize, y: usize| v[y * DEPTH_WIDTH + x];
        assert_eq!(at(&out, 10, 10), at(&f, 13, 8));
        assert_eq!(at(&out, DEPTH_WIDTH - 1, 0), at(&f, DEPTH_WIDTH - 1, 0), "the corner repeats");
        assert_eq!(at(&out, 0, 1), at(&f, 3, 0), "the top row repeats");

        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut same = f.clone();
        random_shift(&mut same, 0, &mut rng);
        assert_eq!(same, f);

        let mut batch: Vec<u8> = (0..64).flat_map(|_| f.clone()).collect();
        random_shift(&mut batch, 4, &mut rng);
        let mut offsets = std::collections::HashSet::new();
        for shifted in batch.chunks_exact(f.len()) {
            let found = (-4..=4i64).flat_map(|dx| (-4..=4i64).map(move |dy| (dx, dy))).find(|&(dx, dy)| {
                shift(&f, &mut out, dx, dy, h, w);
                out == shifted
            });
            offsets.insert(found.expect("each frame is the original shifted within ±4"));
        }
        assert!(offsets.len() > 20, "frames draw their own offsets: {}", offsets.len());
    }
}
