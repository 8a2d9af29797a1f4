//! Tests of what the recipe's TOML refuses: unknown keys, wrong types and names, curves,
//! colours, ranges, missing keys, the kernel's validation and mask rules, each message with
//! its line, key and table.

use super::*;

#[test]
fn unknown_keys_name_line_key_and_layer() {
    let text = &after_a_hillshade_layer("blend = \"multiply\"\nopactiy = 0.5\n");
    let e = fails_at_key(
        "opactiy",
        text,
        7,
        &[
            "unknown key `opactiy` in [[layer]] 2",
            "expected one of",
            "`opacity`",
        ],
    );
    assert!(matches!(e, RecipeError::Syntax { .. }));

    fails(
        "[[layer]]\nkind = \"ao\"\n[layer.mask]\nsource = \"slope\"\nform = 3\n",
        5,
        &["unknown key `form` in [layer.mask] of [[layer]] 1"],
    );
    fails(
        "[output]\nmod = \"rgb\"\n[[layer]]\nkind = \"ao\"\n",
        2,
        &["unknown key `mod` in [output]"],
    );
    fails(
        "title = \"x\"\n[[layer]]\nkind = \"ao\"\n",
        1,
        &["unknown key `title` in the top level"],
    );
    // A multi-line curve above does not confuse the header scan.
    fails(
        "[[layer]]\nkind = \"ao\"\ncurve = [\n  [0, 0],\n  [1, 1]]\n\n[[layer]]\nkind = \"slope\"\nmaxdeg = 3\n",
        9,
        &["unknown key `maxdeg` in [[layer]] 2"],
    );
}

#[test]
fn wrong_types_and_names() {
    fails(
        "[[layer]]\nkind = 3\n",
        2,
        &["key `kind` in [[layer]] 1", "expected a quoted name"],
    );
    fails(
        "[[layer]]\nkind = \"occlusion\"\n",
        2,
        &[
            "key `kind` in [[layer]] 1",
            "unknown value `occlusion`",
            "`hillshade`",
        ],
    );
    fails(
        "[[layer]]\nkind = \"ao\"\nfalloff = \"cubic\"\n",
        3,
        &["key `falloff` in [[layer]] 1", "`quadratic`"],
    );
    fails("[[layer]]\nkind = \"ao\"\nrays = -3\n", 3, &["key `rays`"]);
    fails(
        "[output]\nmode = \"rgb\"\nlight = [255, 300, 0]\n[[layer]]\nkind = \"ao\"\n",
        3,
        &["key `light` in [output]"],
    );
    fails(
        "[[layer]]\nkind = \"ao\"\ncurve = [\n  [0, 0],\n  [1, \"x\"]]\n",
        5,
        &["key `curve` in [[layer]] 1"],
    );
    fails(
        "[[layer]]\nkind = \"ao\"\nblend = \"burn\"\n",
        3,
        &["`blend` in [[layer]] 1", "unknown blend mode", "soft-light"],
    );
    // Non-ASCII text before the error.
    fails(
        "# Höhenrelief, Zürich\n[[layer]]\nkind = \"ao\"\nnote = \"é\"\n",
        4,
        &["unknown key `note` in [[layer]] 1"],
    );
    // TOML syntax errors keep the parser's message.
    fails("[[layer]]\nkind = \"ao\n", 2, &["[[layer]] 1"]);
}

/// The library's enums read by name give the messages of the serde enums they replaced:
/// names in order, or every name and alias sorted.
#[test]
fn library_enum_names_keep_the_messages_of_an_enum() {
    let cases = [
        (
            "kind = \"ao\"\nquality = \"Exact\"",
            "key `quality` in [[layer]] 1: unknown value `Exact`, expected one of `exact`, `high`, `balanced`, `fast`, `draft`",
        ),
        (
            "kind = \"ao\"\nfalloff = \"off\"",
            "key `falloff` in [[layer]] 1: unknown value `off`, expected `quadratic` or `none`",
        ),
        (
            "kind = \"ao\"\nfalloff = 3",
            "key `falloff` in [[layer]] 1: expected a quoted name",
        ),
        (
            "kind = \"hillshade\"\nalg = \"sobel\"",
            "key `alg` in [[layer]] 1: unknown value `sobel`, expected one of `horn`, `zevenbergen`, `zevenbergen-thorne`, `zevenbergenthorne`",
        ),
        (
            "kind = \"hillshade\"\nmode = { single = 1 }",
            "key `single` in [[layer]] 1: expected table, found integer",
        ),
    ];
    for (body, message) in cases {
        let e = fails(&format!("[[layer]]\n{body}\n"), 3, &[]);
        assert_eq!(e.to_string(), format!("recipe.toml line 3: {message}"));
    }
    for (body, alg) in [
        (
            "alg = \"zevenbergen-thorne\"",
            GradientAlg::ZevenbergenThorne,
        ),
        ("alg = \"horn\"", GradientAlg::Horn),
    ] {
        let r = parse(&format!("[[layer]]\nkind = \"hillshade\"\n{body}\n")).unwrap();
        assert!(
            matches!(r.layers[0].kind, LayerKind::Hillshade(p) if p.alg == alg),
            "{body}: {r:?}"
        );
    }
}

#[test]
fn curves_must_be_monotone() {
    let text = &after_a_hillshade_layer(
        "blend = \"multiply\"\ncurve = [[0, 0], [0.4, 0.6], [0.7, 0.3], [1, 1]]\n",
    );
    let e = fails_at_key(
        "curve",
        text,
        7,
        &["`curve` in [[layer]] 2", "point 2 (0.7, 0.3)", "monotone"],
    );
    assert!(matches!(e, RecipeError::Invalid { .. }));
    fails(
        "[output]\ncurve = [[0, 0], [0.5, 0.7], [0.4, 1]]\n[[layer]]\nkind = \"ao\"\n",
        2,
        &["`curve` in [output]", "strictly increase"],
    );
    fails(
        "[[layer]]\nkind = \"ao\"\n[layer.mask]\nsource = \"slope\"\nfrom = 0\nto = 30\ncurve = [[0, 1], [0.5, 0.2], [1, 0.4]]\n",
        7,
        &["`curve` in [layer.mask] of [[layer]] 1", "monotone"],
    );
    fails(
        "[[layer]]\nkind = \"ao\"\nlevels = { black = 0.6, white = 0.4 }\n",
        3,
        &["`levels` in [[layer]] 1", "black point 0.6"],
    );
}

#[test]
fn colours_are_rgb_triples() {
    fails(
        "[output]\nmode = \"rgb\"\nlight = [255, 255, 255, 7]\n[[layer]]\nkind = \"ao\"\n",
        3,
        &[
            "`light` in [output] has 4 values [255, 255, 255, 7]",
            "[r, g, b]",
        ],
    );
    fails(
        "[output]\nmode = \"rgb\"\nshadow = [1, 2]\n[[layer]]\nkind = \"ao\"\n",
        3,
        &["`shadow` in [output] has 2 values"],
    );
}

#[test]
fn curve_points_are_pairs() {
    // The line of the point itself, in a curve written over several lines.
    fails_at_key(
        "curve",
        "[[layer]]\nkind = \"ao\"\ncurve = [\n  [0, 0],\n  [0.5, 0.7, 9],\n  [1, 1]]\n",
        5,
        &[
            "`curve` in [[layer]] 1",
            "point 1 has 3 coordinates (0.5, 0.7, 9)",
            "[x, y]",
        ],
    );
    fails(
        "[output]\ncurve = [[0, 0], [1]]\n[[layer]]\nkind = \"ao\"\n",
        2,
        &["`curve` in [output]", "point 1 has 1 coordinate (1)"],
    );
    fails(
        "[[layer]]\nkind = \"ao\"\n[layer.mask]\nsource = \"slope\"\nfrom = 0\nto = 30\ncurve = [[0, 1, 0], [1, 0]]\n",
        7,
        &["`curve` in [layer.mask] of [[layer]] 1", "point 0 has 3"],
    );
    fails(
        "[[layer]]\nkind = \"ao\"\ncurve = [[0, 0], [], [1, 1]]\n",
        3,
        &["point 1 has 0 coordinates ()"],
    );
}

#[test]
fn curve_and_levels_exclude_each_other() {
    fails(
        "[[layer]]\nkind = \"ao\"\ncurve = [[0, 0], [1, 1]]\nlevels = { gamma = 2 }\n",
        4,
        &["`curve` and `levels`", "[[layer]] 1"],
    );
    fails(
        "[output]\nlevels = { gamma = 2 }\ncurve = [[0, 0], [1, 1]]\n[[layer]]\nkind = \"ao\"\n",
        3,
        &["`curve` and `levels`", "[output]"],
    );
}

#[test]
fn opacity_and_ranges() {
    fails_at_key(
        "opacity",
        "[[layer]]\nkind = \"ao\"\n\nopacity = 1.5\n",
        4,
        &["`opacity` in [[layer]] 1", "1.5 is outside [0, 1]"],
    );
    fails(
        "[[layer]]\nkind = \"ao\"\nopacity = nan\n",
        3,
        &["`opacity`"],
    );
    fails(
        "[[layer]]\nkind = \"ao\"\ndetails = 2\n",
        3,
        &["`details` in [[layer]] 1"],
    );
    fails(
        "[[layer]]\nkind = \"constant\"\nvalue = -0.5\n",
        3,
        &["`value`"],
    );
    fails(
        "[[layer]]\nkind = \"slope\"\nmax_deg = 0\n",
        3,
        &["`max_deg`", "> 0"],
    );
    fails(
        "[[layer]]\nkind = \"elevation\"\nmin = 100\nmax = 100\n",
        4,
        &["`min` and `max`", "differ"],
    );
    fails(
        "[[layer]]\nkind = \"ao\"\n[layer.mask]\nsource = \"slope\"\nfrom = 0\nto = 30\nblur = -1\n",
        7,
        &["`blur` in [layer.mask] of [[layer]] 1"],
    );
}

#[test]
fn missing_required_keys() {
    fails_at_key(
        "max",
        "[[layer]]\nkind = \"ao\"\n\n[[layer]]\nkind = \"elevation\"\nmin = 0\n",
        4,
        &["missing key `max` in [[layer]] 2"],
    );
    fails(
        "[[layer]]\nblend = \"multiply\"\n",
        1,
        &["missing key `kind` in [[layer]] 1"],
    );
    fails(
        "[[layer]]\nkind = \"constant\"\n",
        1,
        &["missing key `value` in [[layer]] 1"],
    );
    fails(
        "[[layer]]\nkind = \"ao\"\n[layer.mask]\nfrom = 1\nto = 2\n",
        3,
        &["missing key `source` in [layer.mask] of [[layer]] 1"],
    );
    fails(
        "[[layer]]\nkind = \"ao\"\n[layer.mask]\nsource = \"elevation\"\nto = 2\n",
        3,
        &["missing key `from` in [layer.mask] of [[layer]] 1"],
    );
    match parse("[output]\nmode = \"grey\"\n") {
        Err(e @ RecipeError::Invalid { line: None, .. }) => {
            assert_eq!(e.key(), Some("layer"));
            assert!(
                e.to_string().starts_with("recipe.toml: no [[layer]]"),
                "{e}"
            );
        }
        other => panic!("expected a missing-layer error, got {other:?}"),
    }
    fails("layer = []\n", 1, &["no [[layer]]"]);
}

#[test]
fn kernel_validation_names_the_key() {
    let text = &after_a_hillshade_layer("rays = 20\nradius = 0.5\n");
    fails_at_key(
        "radius",
        text,
        7,
        &["`radius` in [[layer]] 2", "at least 1"],
    );
    fails(
        "[[layer]]\nkind = \"ao\"\nrays = 0\n",
        3,
        &["`rays` in [[layer]] 1"],
    );
    fails(
        "[[layer]]\nkind = \"ao\"\naperture = 400\n",
        3,
        &["`aperture` in [[layer]] 1"],
    );
    fails(
        "[[layer]]\nkind = \"ao\"\nflat = 0.5\n",
        3,
        &["`flat` in [[layer]] 1"],
    );
    fails(
        "[[layer]]\nkind = \"ao\"\nflat = 3\nflat_gradient = -1\n",
        4,
        &["`flat_gradient` in [[layer]] 1"],
    );
    fails(
        "[[layer]]\nkind = \"ao\"\nflat_distance = 0\n",
        3,
        &["`flat_distance` in [[layer]] 1"],
    );
    // A step larger than the radius is reported at `step`.
    fails(
        "[[layer]]\nkind = \"ao\"\nradius = 2\nstep = 3\n",
        4,
        &["`step` in [[layer]] 1", "larger than the radius"],
    );
    fails(
        "[[layer]]\nkind = \"hillshade\"\n\naltitude = 95\n",
        4,
        &["`altitude` in [[layer]] 1", "[0, 90]"],
    );
    fails(
        "[[layer]]\nkind = \"hillshade\"\nzfactor = 0\n",
        3,
        &["`zfactor` in [[layer]] 1"],
    );
    // The engine's bound, printed readably.
    fails(
        "[[layer]]\nkind = \"hillshade\"\nzfactor = 1e300\n",
        3,
        &["`zfactor` in [[layer]] 1: 1e300; "],
    );
    // A step equal to the radius: every sample has weight 0.
    fails(
        "[[layer]]\nkind = \"ao\"\nradius = 4\nstep = 4\n",
        4,
        &["`step` in [[layer]] 1: 4 cells"],
    );
    fails(
        "[[layer]]\nkind = \"ao\"\nflat = 1e9\n",
        3,
        &["`flat` in [[layer]] 1: 1e9; "],
    );
}

#[test]
fn keys_of_other_kinds_are_rejected() {
    fails(
        "[[layer]]\nkind = \"ao\"\naltitude = 30\n",
        3,
        &[
            "`altitude` in [[layer]] 1 does not apply to kind = \"ao\"",
            "`radius`",
        ],
    );
    fails(
        "[[layer]]\nkind = \"hillshade\"\nradius = 30\n",
        3,
        &["`radius`", "kind = \"hillshade\"", "`altitude`"],
    );
    fails(
        "[output]\nlight = [1, 2, 3]\n[[layer]]\nkind = \"ao\"\n",
        2,
        &["`light` in [output] applies only to mode = \"rgb\""],
    );
}

#[test]
fn mask_rules() {
    fails_at_key(
        "path",
        "[[layer]]\nkind = \"ao\"\n\n[layer.mask]\nsource = \"raster\"\nfrom = 0\n",
        4,
        &["missing key `path` in [layer.mask] of [[layer]] 1"],
    );
    fails(
        "[[layer]]\nkind = \"ao\"\n[layer.mask]\nsource = \"elevation\"\npath = \"a.tif\"\nfrom = 0\nto = 1\n",
        5,
        &["`path`", "only to source = \"raster\""],
    );
    fails_at_key(
        "to",
        "[[layer]]\nkind = \"ao\"\n[layer.mask]\nsource = \"elevation\"\nfrom = 500\nto = 500.0\n",
        6,
        &["`from` and `to` in [layer.mask] of [[layer]] 1", "500"],
    );
    // Inline mask tables work too.
    let r = parse(
        "[[layer]]\nkind = \"ao\"\nmask = { source = \"slope\", from = 30, to = 5, invert = true }\n",
    )
    .unwrap();
    let m = r.layers[0].mask.as_ref().unwrap();
    assert_eq!((m.from, m.to, m.invert), (30.0, 5.0, true));
}
