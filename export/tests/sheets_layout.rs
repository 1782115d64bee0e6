//! Sheet layout: 64-aligned sizes, ground truth above prediction, cell placement.

use export::render::DepthImage;
use export::sheets::{compose, round_up, to_8bit, windows};

fn cell(w: u32, h: u32, value: u16) -> DepthImage {
    // A body-like blob in the middle, background around it.
    let mut data = vec![0u16; (w * h) as usize];
    for j in h / 4..3 * h / 4 {
        for i in w / 4..3 * w / 4 {
            data[(j * w + i) as usize] = value;
        }
    }
    DepthImage {
        width: w,
        height: h,
        data,
    }
}

#[test]
fn gt_row_above_prediction_on_a_64_aligned_canvas() {
    let (w, h, k) = (100, 90, 3);
    let frames = [10usize, 11, 12];
    let gt: Vec<DepthImage> = (0..k)
        .map(|c| cell(w, h, 10000 + 1000 * c as u16))
        .collect();
    let pred: Vec<DepthImage> = (0..k)
        .map(|c| cell(w, h, 40000 + 1000 * c as u16))
        .collect();
    let sheet = compose(&[("gt", &frames, &gt), ("pred", &frames, &pred)]).unwrap();
    let (sw, sh) = sheet.image.dimensions();
    assert_eq!((sw % 64, sh % 64), (0, 0));
    assert_eq!((sw, sh), (round_up(300, 64), round_up(180, 64)));
    assert_eq!(sheet.cells.len(), 6);
    for c in &sheet.cells {
        let src = if c.row == "gt" {
            &gt[c.column]
        } else {
            &pred[c.column]
        };
        assert_eq!(c.frame, frames[c.column]);
        assert_eq!((c.width, c.height), (w, h));
        // Every pixel of the cell is its frame's pixel.
        for j in 0..h {
            for i in 0..w {
                assert_eq!(
                    sheet.image.get_pixel(c.x + i, c.y + j)[0],
                    to_8bit(src.get(i, j))
                );
            }
        }
    }
    let gt_y: Vec<u32> = sheet
        .cells
        .iter()
        .filter(|c| c.row == "gt")
        .map(|c| c.y)
        .collect();
    let pred_y: Vec<u32> = sheet
        .cells
        .iter()
        .filter(|c| c.row == "pred")
        .map(|c| c.y)
        .collect();
    assert!(
        gt_y.iter().all(|&g| pred_y.iter().all(|&p| g + h <= p)),
        "ground truth must be above"
    );
    // Columns left to right in frame order, same x in both rows.
    for col in 0..k {
        let xs: Vec<u32> = sheet
            .cells
            .iter()
            .filter(|c| c.column == col)
            .map(|c| c.x)
            .collect();
        assert_eq!(xs, vec![xs[0]; 2]);
        if col > 0 {
            let prev = sheet.cells.iter().find(|c| c.column == col - 1).unwrap().x;
            assert_eq!(xs[0], prev + w);
        }
    }
    // Padding outside the grid is background.
    let total: u64 = sheet.image.pixels().map(|p| (p[0] > 0) as u64).sum();
    assert_eq!(total, 6 * (w as u64 / 2) * (h as u64 / 2));
}

#[test]
fn single_row_and_bad_input() {
    let frames = [0usize, 1];
    let gt = vec![cell(64, 64, 30000), cell(64, 64, 30000)];
    let sheet = compose(&[("gt", &frames, &gt)]).unwrap();
    assert_eq!(sheet.image.dimensions(), (128, 64));
    let odd = vec![cell(64, 64, 1), cell(32, 64, 1)];
    let e = compose(&[("gt", &frames, &odd)]).err().unwrap();
    assert!(e.to_string().contains("frame 1"), "{e}");
    let short = vec![cell(64, 64, 1)];
    assert!(compose(&[("gt", &frames, &gt), ("pred", &frames[..1], &short)]).is_err());
    assert!(windows(&[0, 1, 2], 4).is_empty());
}
