//! Roles from the hierarchy's shape, for rigs whose names say nothing: the chain
//! from the body root to the highest end is spine, neck and head; the two
//! longest chains going down from the root are the legs; the two going sideways
//! from the upper spine are the arms. Only joints the names left unknown
//! ([`Role::Other`]) are given a role, and only where the names found no head or
//! no pair of legs.

use super::{find, RigJoint, Role, Side};
use glam::DVec3;

/// The path root → `j` (both included).
fn path_to(joints: &[RigJoint], root: usize, mut j: usize) -> Vec<usize> {
    let mut p = vec![j];
    while j != root {
        match joints[j].parent {
            Some(q) => {
                j = q;
                p.push(j);
            }
            None => break,
        }
    }
    p.reverse();
    p
}

fn set(joints: &mut [RigJoint], j: usize, role: Role, side: Side) {
    if joints[j].role == Role::Other && !joints[j].end_site {
        joints[j].role = role;
        joints[j].side = side;
    }
}

/// Limb chain (joints below the branch point, End Sites left out) → roles from
/// the far end: the last is `roles[0]`, the one before `roles[1]` …, any further
/// up `first`.
fn assign_chain(joints: &mut [RigJoint], chain: &[usize], side: Side, roles: &[Role], first: Role) {
    let named: Vec<usize> = chain
        .iter()
        .copied()
        .filter(|&j| !joints[j].end_site)
        .collect();
    for (k, &j) in named.iter().rev().enumerate() {
        set(joints, j, roles.get(k).copied().unwrap_or(first), side);
    }
}

pub(super) fn fill_roles(
    joints: &mut [RigJoint],
    rest: &[DVec3],
    root: usize,
    body: &[usize],
    up: DVec3,
) {
    let has_head = find(joints, Role::Head, Side::Centre).is_some();
    let has_legs = find(joints, Role::Thigh, Side::Left).is_some()
        && find(joints, Role::Thigh, Side::Right).is_some();
    if has_head && has_legs {
        return;
    }
    let leaves: Vec<usize> = body
        .iter()
        .copied()
        .filter(|&j| j != root && !joints.iter().any(|c| c.parent == Some(j)))
        .collect();
    let h = |j: usize| (rest[j] - rest[root]).dot(up);
    let Some(&top) = leaves.iter().max_by(|&&a, &&b| h(a).total_cmp(&h(b))) else {
        return;
    };
    let spine = path_to(joints, root, top);
    if !has_head {
        // root, spine…, neck, head, (head end)
        let named: Vec<usize> = spine[1..]
            .iter()
            .copied()
            .filter(|&j| !joints[j].end_site)
            .collect();
        let n = named.len();
        for (k, &j) in named.iter().enumerate() {
            let role = if k + 1 == n {
                Role::Head
            } else if k + 2 == n && n >= 3 {
                Role::Neck
            } else {
                Role::Spine
            };
            set(joints, j, role, Side::Centre);
        }
    }
    // Limbs: leaves off the spine path, by where they branch and which way they go.
    let on_spine = |j: usize| spine.contains(&j);
    let mut limbs: Vec<(usize, Vec<usize>, f64)> = Vec::new(); // (branch, chain, length)
    for &leaf in &leaves {
        if on_spine(leaf) {
            continue;
        }
        let p = path_to(joints, root, leaf);
        let Some(k) = p.iter().rposition(|&j| on_spine(j)) else {
            continue;
        };
        let chain = p[k + 1..].to_vec();
        let len: f64 = p[k..]
            .windows(2)
            .map(|w| (rest[w[1]] - rest[w[0]]).length())
            .sum();
        // One limb per branch: the longest (a hand's longest finger, the toe end).
        if let Some(e) = limbs.iter_mut().find(|e| e.1.first() == chain.first()) {
            if len > e.2 {
                *e = (p[k], chain, len);
            }
        } else {
            limbs.push((p[k], chain, len));
        }
    }
    let height = leaves.iter().map(|&j| h(j)).fold(f64::MIN, f64::max)
        - leaves.iter().map(|&j| h(j)).fold(f64::MAX, f64::min);
    let down = |c: &Vec<usize>| -> bool { c.last().is_some_and(|&e| h(e) < -0.25 * height) };
    let mut legs: Vec<&(usize, Vec<usize>, f64)> = limbs.iter().filter(|l| down(&l.1)).collect();
    legs.sort_by(|a, b| b.2.total_cmp(&a.2));
    let mut arms: Vec<&(usize, Vec<usize>, f64)> = limbs
        .iter()
        .filter(|l| !down(&l.1) && l.0 != root)
        .collect();
    arms.sort_by(|a, b| b.2.total_cmp(&a.2));
    // Which is left is unknown from the shape alone; the body is symmetric, and
    // the gait cycle is the same on either foot.
    let legs: Vec<(usize, Vec<usize>, f64)> = legs.into_iter().take(2).cloned().collect();
    let arms: Vec<(usize, Vec<usize>, f64)> = arms.into_iter().take(2).cloned().collect();
    if !has_legs && legs.len() == 2 {
        for (l, side) in legs.iter().zip([Side::Left, Side::Right]) {
            let n = l.1.iter().filter(|&&j| !joints[j].end_site).count();
            let roles: &[Role] = if n >= 4 {
                &[Role::Toe, Role::Foot, Role::Shin, Role::Thigh]
            } else {
                &[Role::Foot, Role::Shin, Role::Thigh]
            };
            assign_chain(joints, &l.1, side, roles, Role::HipBone);
        }
    }
    let has_arms = find(joints, Role::UpperArm, Side::Left).is_some()
        && find(joints, Role::UpperArm, Side::Right).is_some();
    if !has_arms && arms.len() == 2 {
        for (a, side) in arms.iter().zip([Side::Left, Side::Right]) {
            // The hand is where the fingers part (the chain's last joint with
            // several children), else the chain's last joint.
            let kids = |j: usize| joints.iter().filter(|c| c.parent == Some(j)).count();
            let hand =
                a.1.iter()
                    .rposition(|&j| kids(j) >= 2)
                    .unwrap_or(a.1.len().saturating_sub(1));
            for &j in &a.1[hand + 1..] {
                set(joints, j, Role::Finger, side);
            }
            assign_chain(
                joints,
                &a.1[..=hand.min(a.1.len().saturating_sub(1))],
                side,
                &[Role::Hand, Role::Forearm, Role::UpperArm],
                Role::Clavicle,
            );
        }
    }
}
