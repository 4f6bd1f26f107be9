//! The images show what the state says: pixel colours at projected positions.

use covla_tabletop::render::{
    BOWL_INSIDE_RGB, BOWL_RIM_RGB, FINGER_OFFSET_CLOSED, FINGER_OFFSET_OPEN, FINGER_RGB, PLATE_RGB,
    TABLE_RGB,
};
use covla_tabletop::scene::{Gripper, Object, Receptacle};
use covla_tabletop::{
    Action, Camera, Colour, Image, ObjectKind, ReceptacleKind, Renderer, Scene, Shape,
};

const COLOURS: [Colour; 7] = [
    Colour::Red,
    Colour::Green,
    Colour::Blue,
    Colour::Yellow,
    Colour::Purple,
    Colour::Orange,
    Colour::Cyan,
];
const SHAPES: [Shape; 4] = [Shape::Cube, Shape::Disc, Shape::Triangle, Shape::Cross];

fn at(img: &Image, cam: &Camera, p: [f32; 2]) -> [u8; 3] {
    let [c, r] = cam.project(p, img.width());
    let Some(px) = img.pixel(c as usize, r as usize) else {
        panic!("{p:?} projects outside the image");
    };
    px
}

fn close(a: [u8; 3], b: [u8; 3], tol: i32) -> bool {
    a.iter().zip(b).all(|(&x, y)| (i32::from(x) - i32::from(y)).abs() <= tol)
}

fn empty_scene(gripper: [f32; 2]) -> Scene {
    Scene {
        objects: vec![],
        receptacles: vec![],
        gripper: Gripper { pos: gripper, closed: false, held: None },
    }
}

#[test]
fn every_object_shows_its_colour_at_its_projected_centre() {
    for res in [32, 64, 256] {
        let mut r = Renderer::new(res, 0.3).unwrap();
        let top = Camera::top();
        for (i, &colour) in COLOURS.iter().enumerate() {
            for (j, &shape) in SHAPES.iter().enumerate() {
                let pos = [-0.6 + 0.2 * i as f32, -0.3 + 0.3 * j as f32];
                let mut s = empty_scene([0.8, -0.8]);
                s.objects.push(Object { kind: ObjectKind::new(colour, shape), pos });
                let img = r.render(&s, &top);
                let got = at(&img, &top, pos);
                // At 32x32 a cross's arm is barely two pixels wide, so its outline bleeds in.
                let tol = if res == 32 && shape == Shape::Cross { 40 } else { 1 };
                assert!(close(got, colour.rgb(), tol), "{res} {colour:?} {shape:?}: {got:?}");
                // Half a table unit away there is only table.
                let off = at(&img, &top, [pos[0], pos[1] + 0.5]);
                assert!(close(off, TABLE_RGB, 1), "{off:?}");
            }
        }
    }
}

#[test]
fn receptacles_render_their_colours() {
    let mut r = Renderer::new(128, 0.3).unwrap();
    let cam = Camera::top();
    let mut s = empty_scene([0.8, -0.8]);
    s.receptacles = vec![
        Receptacle { kind: ReceptacleKind::Plate, pos: [-0.5, 0.4] },
        Receptacle { kind: ReceptacleKind::Bowl, pos: [0.4, 0.4] },
        Receptacle { kind: ReceptacleKind::Zone(Colour::Purple), pos: [0.0, -0.3] },
    ];
    let img = r.render(&s, &cam);
    assert!(close(at(&img, &cam, [-0.5, 0.4]), PLATE_RGB, 1));
    assert!(close(at(&img, &cam, [0.4, 0.4]), BOWL_INSIDE_RGB, 1));
    assert!(close(at(&img, &cam, [0.4 + 0.15, 0.4]), BOWL_RIM_RGB, 1));
    // A zone is a translucent tint: between the table and its colour, nearer the table.
    let zone = at(&img, &cam, [0.0, -0.3]);
    let purple = Colour::Purple.rgb();
    for c in 0..3 {
        let (lo, hi) = (TABLE_RGB[c].min(purple[c]), TABLE_RGB[c].max(purple[c]));
        assert!(zone[c] > lo && zone[c] < hi, "{zone:?}");
    }
    // Its border is solid.
    let border = at(&img, &cam, [0.0 + ReceptacleKind::ZONE_HALF - 0.012, -0.3]);
    assert!(close(border, purple, 2), "{border:?}");
}

#[test]
fn gripper_fingers_show_position_and_open_state_in_the_top_camera() {
    let mut r = Renderer::new(256, 0.3).unwrap();
    let cam = Camera::top();
    let g = [0.2, 0.3];
    let mut s = empty_scene(g);
    // Between open (0.135..0.185) and closed (0.105..0.155) finger spans.
    let probe = [g[0] + 0.175, g[1]];
    let img = r.render(&s, &cam);
    assert!(close(at(&img, &cam, [g[0] + FINGER_OFFSET_OPEN, g[1]]), FINGER_RGB, 1));
    assert!(close(at(&img, &cam, [g[0] - FINGER_OFFSET_OPEN, g[1]]), FINGER_RGB, 1));
    assert!(close(at(&img, &cam, probe), FINGER_RGB, 1));
    assert!(close(at(&img, &cam, g), TABLE_RGB, 1), "nothing between open fingers");
    s.apply(&Action::new(0.0, 0.0, 1.0));
    let img = r.render(&s, &cam);
    assert!(close(at(&img, &cam, [g[0] + FINGER_OFFSET_CLOSED, g[1]]), FINGER_RGB, 1));
    assert!(close(at(&img, &cam, probe), TABLE_RGB, 1));
    // Moving the gripper moves the fingers.
    s.apply(&Action::new(-1.0, -1.0, 1.0));
    let img = r.render(&s, &cam);
    let moved = s.gripper.pos;
    assert!((moved[0] - 0.05).abs() < 1e-6 && (moved[1] - 0.15).abs() < 1e-6);
    assert!(close(at(&img, &cam, [moved[0] + FINGER_OFFSET_CLOSED, moved[1]]), FINGER_RGB, 1));
    assert!(close(at(&img, &cam, [g[0] + FINGER_OFFSET_CLOSED, g[1]]), TABLE_RGB, 1));
}

#[test]
fn wrist_camera_is_centred_on_the_gripper_and_zoomed() {
    let res = 64;
    let half = 0.3;
    let mut r = Renderer::new(res, half).unwrap();
    let mut s = empty_scene([-0.4, 0.2]);
    let red = ObjectKind::new(Colour::Red, Shape::Disc);
    let blue = ObjectKind::new(Colour::Blue, Shape::Cube);
    s.objects.push(Object { kind: red, pos: [-0.4, 0.2] });
    s.objects.push(Object { kind: blue, pos: [-0.4 + 0.15, 0.2 + 0.2] });
    let wrist = r.wrist_camera(&s);
    let img = r.render(&s, &wrist);
    assert!(close(img.pixel(res / 2, res / 2).unwrap(), Colour::Red.rgb(), 1));
    // 0.15 units right and 0.2 up is (0.15, -0.2) / 0.6 * 64 pixels from the centre.
    let (c, row) = (32.0 + 0.15 / 0.6 * 64.0, 32.0 - 0.2 / 0.6 * 64.0);
    assert!(close(img.pixel(c as usize, row as usize).unwrap(), Colour::Blue.rgb(), 1));
    // Grasp and move: the red disc stays at the wrist centre, the world shifts.
    s.apply(&Action::new(0.0, 0.0, 1.0));
    assert_eq!(s.gripper.held, Some(0));
    s.apply(&Action::new(1.0, 0.0, 1.0));
    let img2 = r.render(&s, &r.wrist_camera(&s));
    assert!(close(img2.pixel(res / 2, res / 2).unwrap(), Colour::Red.rgb(), 1));
    let shift = (0.15 / 0.6 * 64.0) as usize;
    assert!(close(img2.pixel(c as usize - shift, row as usize).unwrap(), Colour::Blue.rgb(), 1));
    // Beyond the table's edge the wrist camera sees the floor, not the table.
    let mut edge = empty_scene([0.95, 0.0]);
    edge.gripper.pos = [0.95, 0.95];
    let img3 = r.render(&edge, &r.wrist_camera(&edge));
    assert!(!close(img3.pixel(res - 1, 0).unwrap(), TABLE_RGB, 10));
    assert!(close(img3.pixel(2, res - 1).unwrap(), TABLE_RGB, 1));
}

#[test]
fn held_objects_are_drawn_on_top_and_edges_are_anti_aliased() {
    let mut r = Renderer::new(64, 0.3).unwrap();
    let cam = Camera::top();
    let mut s = empty_scene([0.0, 0.0]);
    s.objects.push(Object { kind: ObjectKind::new(Colour::Green, Shape::Disc), pos: [0.0, 0.0] });
    s.apply(&Action::new(0.0, 0.0, 1.0));
    s.objects.push(Object { kind: ObjectKind::new(Colour::Blue, Shape::Cube), pos: [0.0, 0.0] });
    let img = r.render(&s, &cam);
    assert!(close(at(&img, &cam, [0.0, 0.0]), Colour::Green.rgb(), 1), "held is on top");
    // Along a row through a resting disc, some edge pixel is a strict blend of table and disc.
    let mut s = empty_scene([0.8, -0.8]);
    let pos = [0.013, 0.31];
    s.objects.push(Object { kind: ObjectKind::new(Colour::Red, Shape::Disc), pos });
    let img = r.render(&s, &cam);
    let row = cam.project(pos, 64)[1] as usize;
    let distinct: std::collections::BTreeSet<[u8; 3]> =
        (0..64).map(|c| img.pixel(c, row).unwrap()).collect();
    assert!(distinct.len() >= 4, "expected blended edge pixels, got {distinct:?}");
}
