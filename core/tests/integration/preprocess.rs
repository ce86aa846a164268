//! Depth preprocessing on small hand-computed images, one step at a time.
#![allow(clippy::unwrap_used)]

use heapless::Vec as HVec;
use plyfollow_core::{Crop, DynamicMask, MaskMode, MaskShape, PreprocessError, PreprocessParams, Preprocessor, StaticMask};

/// Runs the preprocessor on a `w × h` image and returns the output in millimetres (rounded), so
/// expectations read like the input.
fn run(params: PreprocessParams, w: u32, h: u32, img: &[u16], dynamic: &DynamicMask) -> Vec<u32> {
    let p = Preprocessor::new(params, w, h).unwrap();
    let mut scratch = vec![0u16; p.scratch_len()];
    let mut out = vec![0f32; p.output_len()];
    p.run(img, w, h, dynamic, &mut scratch, &mut out).unwrap();
    out.iter().map(|m| (m * 1000.0).round() as u32).collect()
}

/// Same size in and out, wide window, no masks: only what a test sets.
fn identity(w: u32, h: u32) -> PreprocessParams {
    PreprocessParams {
        min_depth_mm: 1,
        max_depth_mm: 65535,
        output_width: w,
        output_height: h,
        ..PreprocessParams::default()
    }
}

fn shapes(list: Vec<MaskShape>) -> StaticMask {
    StaticMask {
        shapes: HVec::from_slice(&list).unwrap(),
    }
}

fn poly(mode: MaskMode, v: &[[f32; 2]]) -> MaskShape {
    MaskShape::Polygon {
        mode,
        vertices: HVec::from_slice(v).unwrap(),
    }
}

#[test]
fn the_depth_window_zeroes_what_is_outside_it_and_converts_to_metres() {
    let params = PreprocessParams {
        min_depth_mm: 200,
        max_depth_mm: 2000,
        ..identity(5, 1)
    };
    let p = Preprocessor::new(params, 5, 1).unwrap();
    let (mut s, mut out) = (vec![0; 5], vec![0.0; 5]);
    let stats = p
        .run(&[0, 199, 200, 2000, 2001], 5, 1, &DynamicMask::None, &mut s, &mut out)
        .unwrap();
    assert_eq!(out, vec![0.0, 0.0, 0.2, 2.0, 0.0]);
    assert_eq!((stats.valid_input, stats.valid_output), (2, 2));
}

#[test]
fn static_rects_keep_and_remove() {
    let img = vec![100u16; 5 * 4];
    let keep = MaskShape::Rect {
        mode: MaskMode::Keep,
        u0: 1,
        v0: 1,
        u1: 4,
        v1: 3,
    };
    let remove = MaskShape::Rect {
        mode: MaskMode::Remove,
        u0: 2,
        v0: 0,
        u1: 3,
        v1: 4,
    };
    let out = run(
        PreprocessParams {
            static_mask: shapes(vec![keep, remove]),
            ..identity(5, 4)
        },
        5,
        4,
        &img,
        &DynamicMask::None,
    );
    #[rustfmt::skip]
    let expected = vec![
        0,   0, 0,   0, 0,
        0, 100, 0, 100, 0,
        0, 100, 0, 100, 0,
        0,   0, 0,   0, 0,
    ];
    assert_eq!(out, expected);
}

#[test]
fn a_half_plane_keeps_its_non_negative_side_inclusively() {
    let img = vec![100u16; 4 * 3];
    // u + v - 3 >= 0: the lower right triangle including the anti-diagonal u + v = 3.
    let hp = MaskShape::HalfPlane { a: 1.0, b: 1.0, c: -3.0 };
    let out = run(
        PreprocessParams {
            static_mask: shapes(vec![hp]),
            ..identity(4, 3)
        },
        4,
        3,
        &img,
        &DynamicMask::None,
    );
    #[rustfmt::skip]
    assert_eq!(out, vec![
        0,   0,   0, 100,
        0,   0, 100, 100,
        0, 100, 100, 100,
    ]);
    // The other orientation: -u + 1 >= 0 keeps u <= 1 (inclusive).
    let hp = MaskShape::HalfPlane { a: -1.0, b: 0.0, c: 1.0 };
    let out = run(
        PreprocessParams {
            static_mask: shapes(vec![hp]),
            ..identity(4, 1)
        },
        4,
        1,
        &[5, 6, 7, 8],
        &DynamicMask::None,
    );
    assert_eq!(out, vec![5, 6, 0, 0]);
}

#[test]
fn masks_that_leave_nothing_of_a_row_or_start_outside_the_crop_are_fine() {
    // u >= 10 on a 4-wide image: nothing survives; u <= -3: nothing; a keep-rect right of the
    // crop: nothing; a tag box left of it: nothing.
    let img = vec![100u16; 4 * 2];
    for hp in [
        MaskShape::HalfPlane { a: 1.0, b: 0.0, c: -10.0 },
        MaskShape::HalfPlane { a: -1.0, b: 0.0, c: -3.0 },
        MaskShape::Rect {
            mode: MaskMode::Keep,
            u0: 6,
            v0: 0,
            u1: 9,
            v1: 2,
        },
    ] {
        let out = run(
            PreprocessParams {
                static_mask: shapes(vec![hp.clone()]),
                ..identity(4, 2)
            },
            4,
            2,
            &img,
            &DynamicMask::None,
        );
        assert_eq!(out, vec![0; 8], "{hp:?}");
    }
    let left = DynamicMask::TagBox {
        corners: HVec::from_slice(&[[-9.0, 0.0], [-5.0, 1.0]]).unwrap(),
    };
    assert_eq!(run(identity(4, 2), 4, 2, &img, &left), vec![0; 8]);
    let right = DynamicMask::TagBox {
        corners: HVec::from_slice(&[[50.0, 0.0], [60.0, 1.0]]).unwrap(),
    };
    assert_eq!(run(identity(4, 2), 4, 2, &img, &right), vec![0; 8]);
}

#[test]
fn polygons_keep_or_remove_their_inside_by_the_even_odd_rule() {
    let img = vec![100u16; 5 * 5];
    // A diamond around (2, 2) with half-diagonal 1.5: pixels with |u-2| + |v-2| < 1.5.
    let diamond = [[2.0, 0.5], [3.5, 2.0], [2.0, 3.5], [0.5, 2.0]];
    let out = run(
        PreprocessParams {
            static_mask: shapes(vec![poly(MaskMode::Keep, &diamond)]),
            ..identity(5, 5)
        },
        5,
        5,
        &img,
        &DynamicMask::None,
    );
    #[rustfmt::skip]
    assert_eq!(out, vec![
        0,   0,   0,   0, 0,
        0,   0, 100,   0, 0,
        0, 100, 100, 100, 0,
        0,   0, 100,   0, 0,
        0,   0,   0,   0, 0,
    ]);
    let out = run(
        PreprocessParams {
            static_mask: shapes(vec![poly(MaskMode::Remove, &diamond)]),
            ..identity(5, 5)
        },
        5,
        5,
        &img,
        &DynamicMask::None,
    );
    assert_eq!(out.iter().filter(|&&d| d == 0).count(), 5);
    assert_eq!(out[2 * 5 + 2], 0);
}

#[test]
fn a_tag_box_keeps_the_box_spanned_by_the_corners() {
    let img = vec![100u16; 6 * 4];
    let corners = DynamicMask::TagBox {
        corners: HVec::from_slice(&[[4.2, 0.9], [1.0, 2.0], [3.0, 2.5]]).unwrap(),
    };
    let out = run(identity(6, 4), 6, 4, &img, &corners);
    // u in [1, 4.2], v in [0.9, 2.5]: columns 1..=4, rows 1..=2.
    #[rustfmt::skip]
    assert_eq!(out, vec![
        0,   0,   0,   0,   0, 0,
        0, 100, 100, 100, 100, 0,
        0, 100, 100, 100, 100, 0,
        0,   0,   0,   0,   0, 0,
    ]);
}

#[test]
fn the_hands_line_zeroes_the_persons_side() {
    let img = vec![100u16; 4 * 4];
    // Hands at (0, 1.5) and (3, 1.5): a horizontal line; the robot is seen at the bottom.
    let hands = DynamicMask::HandsLine {
        a: [0.0, 1.5],
        b: [3.0, 1.5],
    };
    let params = PreprocessParams {
        robot_side_px: [2.0, 3.0],
        ..identity(4, 4)
    };
    let out = run(params.clone(), 4, 4, &img, &hands);
    assert_eq!(out, [vec![0; 8], vec![100; 8]].concat());
    // The order of the hands does not matter, the robot's side does.
    let swapped = DynamicMask::HandsLine {
        a: [3.0, 1.5],
        b: [0.0, 1.5],
    };
    assert_eq!(run(params.clone(), 4, 4, &img, &swapped), [vec![0; 8], vec![100; 8]].concat());
    let from_top = PreprocessParams {
        robot_side_px: [2.0, 0.0],
        ..params
    };
    assert_eq!(run(from_top, 4, 4, &img, &hands), [vec![100; 8], vec![0; 8]].concat());
}

#[test]
fn the_crop_selects_a_window() {
    let img: Vec<u16> = (1..=16).collect(); // 4×4, row-major 1..16
    let params = PreprocessParams {
        crop: Some(Crop {
            u0: 1,
            v0: 2,
            width: 2,
            height: 2,
        }),
        ..identity(2, 2)
    };
    assert_eq!(run(params, 4, 4, &img, &DynamicMask::None), vec![10, 11, 14, 15]);
}

#[test]
fn resizing_averages_valid_pixels_only_and_keeps_the_silhouette() {
    // 4×4 → 2×2: each output pixel averages a 2×2 block.
    #[rustfmt::skip]
    let img = vec![
        1000, 1000,   800,    0,
        1000,    0,     0,    0,
        2000, 2000,  1200, 1300,
           0,    0,  1400, 1500,
    ];
    let out = run(identity(2, 2), 4, 4, &img, &DynamicMask::None);
    // 3 of 4 valid → mean of the valid (a 0 does not drag it down); 1 of 4 → missing;
    // exactly half → kept; all valid → plain mean.
    assert_eq!(out, vec![1000, 0, 2000, 1350]);
}

#[test]
fn resizing_by_a_fractional_factor_weights_partial_coverage() {
    // 3 → 2 columns: output 0 covers [0, 1.5): pixel 0 fully, pixel 1 half; output 1 covers
    // [1.5, 3): pixel 1 half, pixel 2 fully.
    let out = run(identity(2, 1), 3, 1, &[900, 1200, 1500], &DynamicMask::None);
    assert_eq!(out, vec![1000, 1400]);
    // A missing middle pixel: output 0 has valid coverage 1 of 1.5 (kept, value 900).
    let out = run(identity(2, 1), 3, 1, &[900, 0, 1500], &DynamicMask::None);
    assert_eq!(out, vec![900, 1500]);
    // Up-sampling 2 → 4 repeats pixels (nearest).
    let out = run(identity(4, 1), 2, 1, &[700, 0], &DynamicMask::None);
    assert_eq!(out, vec![700, 700, 0, 0]);
}

#[test]
fn the_whole_pipeline_in_order() {
    // 8×8 of 1500 mm with a near object (100 mm) and a far one (5000 mm); remove the left
    // column, crop the middle 4×4, resize to 2×2.
    let mut img = vec![1500u16; 64];
    img[2 * 8 + 2] = 100;
    img[5 * 8 + 5] = 5000;
    let params = PreprocessParams {
        min_depth_mm: 250,
        max_depth_mm: 2000,
        static_mask: shapes(vec![MaskShape::Rect {
            mode: MaskMode::Remove,
            u0: 0,
            v0: 0,
            u1: 3,
            v1: 8,
        }]),
        crop: Some(Crop {
            u0: 2,
            v0: 2,
            width: 4,
            height: 4,
        }),
        output_width: 2,
        output_height: 2,
        robot_side_px: [0.0, 0.0],
    };
    // Crop columns 2..6: column 2 is removed. Top-left block: columns 2–3 → only column 3 valid
    // (2 of 4): kept. Bottom-right block holds the 5000 mm pixel (outside the window): 3 of 4.
    assert_eq!(run(params, 8, 8, &img, &DynamicMask::None), vec![1500, 1500, 1500, 1500]);
}

#[test]
fn bad_parameters_and_buffers_are_named_errors() {
    let err = |p: PreprocessParams, w, h| Preprocessor::new(p, w, h).unwrap_err();
    let e = err(
        PreprocessParams {
            min_depth_mm: 900,
            max_depth_mm: 900,
            ..PreprocessParams::default()
        },
        512,
        512,
    );
    assert!(matches!(e, PreprocessError::Param { param: "min_depth_mm", .. }), "{e}");
    let e = err(
        PreprocessParams {
            crop: Some(Crop {
                u0: 400,
                v0: 0,
                width: 200,
                height: 100,
            }),
            ..PreprocessParams::default()
        },
        512,
        512,
    );
    assert!(e.to_string().contains("crop"), "{e}");
    let e = err(
        PreprocessParams {
            output_width: 10,
            ..PreprocessParams::default()
        },
        512,
        512,
    );
    assert!(e.to_string().contains("8×"), "{e}");
    let e = err(
        PreprocessParams {
            output_width: 1024,
            ..PreprocessParams::default()
        },
        512,
        512,
    );
    assert!(e.to_string().contains("output_width"), "{e}");
    let e = err(
        PreprocessParams {
            static_mask: shapes(vec![poly(MaskMode::Keep, &[[0.0, 0.0], [1.0, f32::NAN], [2.0, 0.0]])]),
            ..PreprocessParams::default()
        },
        512,
        512,
    );
    assert!(e.to_string().contains("static_mask"), "{e}");

    let p = Preprocessor::new(PreprocessParams::default(), 512, 512).unwrap();
    let img = vec![1000u16; 512 * 512];
    let mut s = vec![0u16; p.scratch_len()];
    let mut out = vec![0f32; p.output_len()];
    let e = p.run(&img, 320, 288, &DynamicMask::None, &mut s, &mut out).unwrap_err();
    assert!(matches!(e, PreprocessError::FrameSize { .. }), "{e}");
    let e = p.run(&img[1..], 512, 512, &DynamicMask::None, &mut s, &mut out).unwrap_err();
    assert!(matches!(e, PreprocessError::BufferLength { buffer: "depth", .. }), "{e}");
    let e = p.run(&img, 512, 512, &DynamicMask::None, &mut s, &mut out[1..]).unwrap_err();
    assert!(matches!(e, PreprocessError::BufferLength { buffer: "out", .. }), "{e}");
    let same = DynamicMask::HandsLine {
        a: [5.0, 5.0],
        b: [5.0, 5.0],
    };
    let e = p.run(&img, 512, 512, &same, &mut s, &mut out).unwrap_err();
    assert!(matches!(e, PreprocessError::DynamicMask { .. }), "{e}");
    // A valid run over the default 512×512 → 224×224.
    let stats = p.run(&img, 512, 512, &DynamicMask::None, &mut s, &mut out).unwrap();
    assert_eq!(stats.valid_output as usize, 224 * 224);
    assert!(out.iter().all(|&m| (m - 1.0).abs() < 1e-6));
}

#[test]
fn parameters_load_from_toml_with_shapes() {
    let text = r#"
min_depth_mm = 300
max_depth_mm = 1800
output_width = 224
output_height = 224
crop = { u0 = 32, v0 = 0, width = 448, height = 448 }
robot_side_px = [256.0, 500.0]

[[static_mask]]
shape = "rect"
mode = "remove"
u0 = 200
v0 = 440
u1 = 312
v1 = 512

[[static_mask]]
shape = "half_plane"
a = 0.0
b = 1.0
c = -10.0

[[static_mask]]
shape = "polygon"
mode = "keep"
vertices = [[0.0, 0.0], [511.0, 0.0], [511.0, 511.0], [0.0, 511.0]]
"#;
    let p: PreprocessParams = toml::from_str(text).unwrap();
    assert_eq!(p.static_mask.shapes.len(), 3);
    assert!(Preprocessor::new(p, 512, 512).is_ok());
    let bad = toml::from_str::<PreprocessParams>("[[static_mask]]\nshape = \"circle\"\n").unwrap_err();
    assert!(bad.to_string().contains("circle"), "{bad}");
}

/// The shapes of a static mask as a user writes them in TOML, the same in JSON (serde_json's
/// compact output: the tag first, then the variant's fields in order), and the values they mean.
fn written_shapes() -> [(&'static str, &'static str, MaskShape); 3] {
    [
        (
            "shape = \"rect\"\nmode = \"remove\"\nu0 = 1\nv0 = 2\nu1 = 30\nv1 = 40\n",
            r#"{"shape":"rect","mode":"remove","u0":1,"v0":2,"u1":30,"v1":40}"#,
            MaskShape::Rect {
                mode: MaskMode::Remove,
                u0: 1,
                v0: 2,
                u1: 30,
                v1: 40,
            },
        ),
        (
            "shape = \"polygon\"\nmode = \"keep\"\nvertices = [[0.0, 0.0], [10.0, 0.0], [5.0, 8.0]]\n",
            r#"{"shape":"polygon","mode":"keep","vertices":[[0.0,0.0],[10.0,0.0],[5.0,8.0]]}"#,
            poly(MaskMode::Keep, &[[0.0, 0.0], [10.0, 0.0], [5.0, 8.0]]),
        ),
        (
            "shape = \"half_plane\"\na = 0.1\nb = 1.0\nc = -20.0\n",
            r#"{"shape":"half_plane","a":0.1,"b":1.0,"c":-20.0}"#,
            MaskShape::HalfPlane { a: 0.1, b: 1.0, c: -20.0 },
        ),
    ]
}

/// The dynamic masks as the mask hints carry them in JSON (serde_json's compact output), and the
/// values they mean.
fn json_dynamic_masks() -> [(&'static str, DynamicMask); 3] {
    [
        (
            r#"{"kind":"hands_line","a":[100.0,80.0],"b":[400.0,85.0]}"#,
            DynamicMask::HandsLine {
                a: [100.0, 80.0],
                b: [400.0, 85.0],
            },
        ),
        (
            r#"{"kind":"tag_box","corners":[[40.0,30.0],[470.0,300.0]]}"#,
            DynamicMask::TagBox {
                corners: HVec::from_slice(&[[40.0, 30.0], [470.0, 300.0]]).unwrap(),
            },
        ),
        (r#"{"kind":"none"}"#, DynamicMask::None),
    ]
}

#[test]
fn every_mask_shape_round_trips_through_toml_and_json() {
    for (text, json, shape) in written_shapes() {
        // Inside the parameters, as an array of tables.
        let p: PreprocessParams = toml::from_str(&format!("[[static_mask]]\n{text}")).unwrap();
        assert_eq!(p.static_mask.shapes.as_slice(), core::slice::from_ref(&shape), "{text}");
        let written = toml::to_string(&p).unwrap();
        assert!(written.ends_with(&format!("[[static_mask]]\n{text}")), "{written}");
        assert_eq!(toml::from_str::<PreprocessParams>(&written).unwrap(), p);
        // Alone, the shape is the same table.
        assert_eq!(toml::from_str::<MaskShape>(text).unwrap(), shape);
        assert_eq!(toml::to_string(&shape).unwrap(), text);
        // JSON.
        assert_eq!(serde_json::from_str::<MaskShape>(json).unwrap(), shape, "{json}");
        assert_eq!(serde_json::to_string(&shape).unwrap(), json);
    }
    // An inline array of tables reads the same.
    let inline: PreprocessParams = toml::from_str(r#"static_mask = [{ shape = "half_plane", a = 0.1, b = 1.0, c = -20.0 }]"#).unwrap();
    assert_eq!(inline.static_mask.shapes[0], MaskShape::HalfPlane { a: 0.1, b: 1.0, c: -20.0 });
    // Integers are accepted where a float is expected, as before.
    let int: MaskShape = toml::from_str("shape = \"half_plane\"\na = 1\nb = 0\nc = -20\n").unwrap();
    assert_eq!(int, MaskShape::HalfPlane { a: 1.0, b: 0.0, c: -20.0 });
}

#[test]
fn every_dynamic_mask_round_trips_through_json_and_toml() {
    for (json, mask) in json_dynamic_masks() {
        assert_eq!(serde_json::from_str::<DynamicMask>(json).unwrap(), mask, "{json}");
        assert_eq!(serde_json::to_string(&mask).unwrap(), json);
        // With spaces and the fields in another order (the tag last).
        let value: serde_json::Value = serde_json::from_str(json).unwrap();
        let serde_json::Value::Object(fields) = value else {
            panic!("{json}")
        };
        let reordered: Vec<String> = fields.iter().rev().map(|(k, v)| format!("{k:?}: {v}")).collect();
        let reordered = format!("{{ {} }}", reordered.join(", "));
        assert_eq!(serde_json::from_str::<DynamicMask>(&reordered).unwrap(), mask, "{reordered}");
        // TOML holds the same table.
        let text = toml::to_string(&mask).unwrap();
        assert_eq!(toml::from_str::<DynamicMask>(&text).unwrap(), mask, "{text}");
    }
    // The documented examples, with spaces.
    let hands: DynamicMask = serde_json::from_str(r#"{"kind": "hands_line", "a": [100.0, 80.0], "b": [400.0, 85.0]}"#).unwrap();
    assert_eq!(hands, json_dynamic_masks()[0].1);
    let tags: DynamicMask = serde_json::from_str(r#"{"kind": "tag_box", "corners": [[40.0, 30.0], [470.0, 300.0]]}"#).unwrap();
    assert_eq!(tags, json_dynamic_masks()[1].1);
    assert_eq!(
        serde_json::from_str::<DynamicMask>(r#"{"kind": "none"}"#).unwrap(),
        DynamicMask::None
    );
}

/// The message of a failed read, asserting that it names every one of `words`.
#[track_caller]
fn error_names<T: std::fmt::Debug>(result: Result<T, impl std::fmt::Display>, words: &[&str]) {
    let e = result.unwrap_err().to_string();
    for w in words {
        assert!(e.contains(w), "{w:?} not in {e:?}");
    }
}

#[test]
fn a_missing_field_is_named_with_the_kind() {
    error_names(
        toml::from_str::<PreprocessParams>("[[static_mask]]\nshape = \"rect\"\nmode = \"remove\"\nu0 = 1\nv0 = 2\nu1 = 3\n"),
        &["missing field `v1`", "rect"],
    );
    error_names(
        toml::from_str::<MaskShape>("shape = \"polygon\"\nvertices = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]\n"),
        &["missing field `mode`", "polygon"],
    );
    error_names(
        toml::from_str::<MaskShape>("shape = \"half_plane\"\na = 0.1\nb = 1.0\n"),
        &["missing field `c`", "half_plane"],
    );
    error_names(
        serde_json::from_str::<DynamicMask>(r#"{"kind": "hands_line", "a": [100.0, 80.0]}"#),
        &["missing field `b`", "hands_line"],
    );
    error_names(
        serde_json::from_str::<DynamicMask>(r#"{"kind": "tag_box"}"#),
        &["missing field `corners`", "tag_box"],
    );
    // The tag itself.
    error_names(toml::from_str::<MaskShape>("mode = \"keep\"\n"), &["missing field `shape`"]);
    error_names(
        serde_json::from_str::<DynamicMask>(r#"{"a": [1.0, 2.0]}"#),
        &["missing field `kind`"],
    );
    // A null is not a value.
    error_names(
        serde_json::from_str::<DynamicMask>(r#"{"kind": "hands_line", "a": [1.0, 2.0], "b": null}"#),
        &["`b`"],
    );
}

#[test]
fn a_field_of_another_kind_is_rejected() {
    error_names(
        toml::from_str::<PreprocessParams>("[[static_mask]]\nshape = \"half_plane\"\na = 0.1\nb = 1.0\nc = -20.0\nvertices = []\n"),
        &["`vertices`", "half_plane"],
    );
    error_names(
        toml::from_str::<MaskShape>("shape = \"half_plane\"\nmode = \"keep\"\na = 0.1\nb = 1.0\nc = -20.0\n"),
        &["`mode`", "half_plane"],
    );
    error_names(
        toml::from_str::<MaskShape>("shape = \"rect\"\nmode = \"keep\"\nu0 = 1\nv0 = 2\nu1 = 3\nv1 = 4\na = 1.0\n"),
        &["`a`", "rect"],
    );
    error_names(
        toml::from_str::<MaskShape>("shape = \"polygon\"\nmode = \"keep\"\nvertices = []\nu0 = 1\n"),
        &["`u0`", "polygon"],
    );
    error_names(
        serde_json::from_str::<DynamicMask>(r#"{"kind": "hands_line", "a": [1.0, 2.0], "b": [3.0, 4.0], "corners": [[1.0, 2.0]]}"#),
        &["`corners`", "hands_line"],
    );
    error_names(
        serde_json::from_str::<DynamicMask>(r#"{"kind": "tag_box", "corners": [[1.0, 2.0]], "a": [1.0, 2.0]}"#),
        &["`a`", "tag_box"],
    );
    error_names(
        serde_json::from_str::<DynamicMask>(r#"{"kind": "none", "a": [1.0, 2.0]}"#),
        &["`a`", "none"],
    );
}

#[test]
fn unknown_fields_and_kinds_are_rejected() {
    // A field no kind has.
    error_names(
        toml::from_str::<PreprocessParams>("[[static_mask]]\nshape = \"half_plane\"\na = 0.1\nb = 1.0\nc = -20.0\nzzz = 1\n"),
        &["unknown field `zzz`"],
    );
    error_names(
        serde_json::from_str::<DynamicMask>(r#"{"kind": "hands_line", "a": [1.0, 2.0], "b": [3.0, 4.0], "zzz": 1}"#),
        &["unknown field `zzz`"],
    );
    error_names(
        serde_json::from_str::<DynamicMask>(r#"{"kind": "none", "zzz": 1}"#),
        &["unknown field `zzz`"],
    );
    // A kind that does not exist.
    error_names(
        toml::from_str::<PreprocessParams>("[[static_mask]]\nshape = \"circle\"\n"),
        &["unknown variant `circle`"],
    );
    error_names(
        serde_json::from_str::<DynamicMask>(r#"{"kind": "blob"}"#),
        &["unknown variant `blob`"],
    );
    error_names(
        serde_json::from_str::<DynamicMask>(r#"{"kind": "HandsLine", "a": [1.0, 2.0], "b": [3.0, 4.0]}"#),
        &["unknown variant `HandsLine`"],
    );
    // The tag given twice, or not as a name.
    error_names(
        serde_json::from_str::<DynamicMask>(r#"{"kind": "none", "kind": "none"}"#),
        &["duplicate field `kind`"],
    );
    assert!(serde_json::from_str::<DynamicMask>(r#"{"kind": 3}"#).is_err());
    assert!(serde_json::from_str::<DynamicMask>(r#""none""#).is_err());
    // Other values than the variant's.
    error_names(
        toml::from_str::<MaskShape>("shape = \"rect\"\nmode = \"sideways\"\nu0 = 1\nv0 = 2\nu1 = 3\nv1 = 4\n"),
        &["unknown variant `sideways`"],
    );
    let too_many = format!(r#"{{"kind": "tag_box", "corners": [{}]}}"#, vec!["[1.0, 2.0]"; 17].join(", "));
    assert!(serde_json::from_str::<DynamicMask>(&too_many).is_err());
}

/// The masked area averaging written out per output pixel (the formula of the module's docs, in
/// its summation order: `Σ_j wy_j · Σ_k wx_k · d_jk`, each sum from 0.0 in tap order), on an image
/// that needs no masking.
fn area_average_reference(img: &[u16], w: usize, h: usize, ow: usize, oh: usize) -> Vec<f32> {
    fn taps(src: usize, dst: usize) -> Vec<(usize, Vec<f32>, f32)> {
        let scale = src as f32 / dst as f32;
        (0..dst)
            .map(|o| {
                let x0 = o as f32 * scale;
                let x1 = ((o + 1) as f32 * scale).min(src as f32);
                let first = x0.floor() as usize;
                let last = (x1.ceil() as usize).clamp(first + 1, src);
                let ws: Vec<f32> = (first..last)
                    .map(|i| (x1.min(i as f32 + 1.0) - x0.max(i as f32)).max(0.0))
                    .collect();
                let total = ws.iter().sum();
                (first, ws, total)
            })
            .collect()
    }
    let (xt, yt) = (taps(w, ow), taps(h, oh));
    let mut out = Vec::with_capacity(ow * oh);
    for (ys, yw, ytot) in &yt {
        for (xs, xw, xtot) in &xt {
            let (mut sum, mut wv) = (0.0f32, 0.0f32);
            for (j, &wy) in yw.iter().enumerate() {
                let (mut rs, mut rv) = (0.0f32, 0.0f32);
                for (k, &wx) in xw.iter().enumerate() {
                    let d = img[(ys + j) * w + xs + k];
                    rs += wx * f32::from(d);
                    rv += if d != 0 { wx } else { 0.0 };
                }
                sum += wy * rs;
                wv += wy * rv;
            }
            let wt = xtot * ytot;
            out.push(if wv > 0.0 && wv >= 0.5 * wt { sum / wv * 1e-3 } else { 0.0 });
        }
    }
    out
}

#[test]
fn separable_resampling_is_bit_identical_to_the_per_pixel_formula() {
    // Sizes around the implementation's edges: odd output widths (pixels are resampled in pairs),
    // widths over one horizontal chunk (64 output pixels) and not a multiple of it, scale exactly
    // 1, 2 and 8, fractional scales whose last footprint is shorter than the others (its taps are
    // padded and moved left), and up-sampling.
    let sizes = [
        (1, 1, 1, 1),
        (7, 5, 7, 5),
        (64, 3, 32, 3),
        (131, 9, 65, 4),
        (200, 37, 129, 37),
        (512, 21, 224, 9),
        (448, 16, 224, 8),
        (1000, 8, 125, 1),
        (3, 2, 8, 5),
        (50, 7, 127, 13),
        (301, 299, 300, 123),
    ];
    let mut seed = 0x2545_f491_4f6c_dd1d_u64;
    for (w, h, ow, oh) in sizes {
        let img: Vec<u16> = (0..w * h)
            .map(|_| {
                seed ^= seed << 13;
                seed ^= seed >> 7;
                seed ^= seed << 17;
                // About one pixel in five missing, the rest anywhere in the u16 range.
                if seed.is_multiple_of(5) { 0 } else { (seed >> 16) as u16 | 1 }
            })
            .collect();
        let params = PreprocessParams {
            min_depth_mm: 1,
            max_depth_mm: 65535,
            output_width: ow,
            output_height: oh,
            ..PreprocessParams::default()
        };
        let p = Preprocessor::new(params, w, h).unwrap();
        let mut scratch = vec![0u16; p.scratch_len()];
        let mut out = vec![f32::NAN; p.output_len()];
        let stats = p.run(&img, w, h, &DynamicMask::None, &mut scratch, &mut out).unwrap();
        let expected = area_average_reference(&img, w as usize, h as usize, ow as usize, oh as usize);
        let bits = |v: &[f32]| v.iter().map(|m| m.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&out), bits(&expected), "{w}×{h} → {ow}×{oh}");
        assert_eq!(stats.valid_output as usize, expected.iter().filter(|&&m| m != 0.0).count());
        assert_eq!(stats.valid_input as usize, img.iter().filter(|&&d| d != 0).count());
    }
}
