//! The roadmap's node store and connectivity: union-find with member lists, so that whenever a
//! component joins the start component its nodes' cells are marked at once. Coverage (and the
//! score) is therefore always current, at O(1) amortised per node.

use dexopt_common::coverage::{Cell, Coverage, NO_CELL};
use dexopt_common::robot::Config;

/// Node id of the start configuration `q0 = 0`.
pub const START: u32 = 0;

pub struct Roadmap {
    pub q: Vec<Config>,
    pub tip: Vec<[f64; 3]>,
    pub cell: Vec<Cell>,
    parent: Vec<u32>,
    size: Vec<u32>,
    /// Circular singly linked member list per component.
    next: Vec<u32>,
    components: usize,
    pub coverage: Coverage,
    /// For every reached cell, the node that first reached it (if witnesses are kept).
    witness: Option<Vec<u32>>,
}

impl Roadmap {
    pub fn new(goals: usize, capacity: usize, keep_witnesses: bool) -> Self {
        Self {
            q: Vec::with_capacity(capacity),
            tip: Vec::with_capacity(capacity),
            cell: Vec::with_capacity(capacity),
            parent: Vec::with_capacity(capacity),
            size: Vec::with_capacity(capacity),
            next: Vec::with_capacity(capacity),
            components: 0,
            coverage: Coverage::new(goals),
            witness: keep_witnesses
                .then(|| vec![u32::MAX; goals * dexopt_common::icosphere::TRIANGLES]),
        }
    }

    pub fn len(&self) -> usize {
        self.q.len()
    }

    pub fn is_empty(&self) -> bool {
        self.q.is_empty()
    }

    pub fn components(&self) -> usize {
        self.components
    }

    /// Adds a collision-free node as its own component; returns its id.
    pub fn add(&mut self, q: Config, tip: [f64; 3], cell: Cell) -> u32 {
        let id = self.q.len() as u32;
        self.q.push(q);
        self.tip.push(tip);
        self.cell.push(cell);
        self.parent.push(id);
        self.size.push(1);
        self.next.push(id);
        self.components += 1;
        if id == START {
            self.mark(id);
        }
        id
    }

    #[inline]
    fn mark(&mut self, id: u32) {
        let c = self.cell[id as usize];
        if c != NO_CELL
            && self.coverage.mark(c)
            && let Some(w) = &mut self.witness
        {
            w[c as usize] = id;
        }
    }

    /// Root without path compression (usable while the roadmap is shared read-only).
    #[inline]
    pub fn find_frozen(&self, mut x: u32) -> u32 {
        while self.parent[x as usize] != x {
            x = self.parent[x as usize];
        }
        x
    }

    #[inline]
    fn find(&mut self, mut x: u32) -> u32 {
        while self.parent[x as usize] != x {
            let p = self.parent[x as usize];
            let gp = self.parent[p as usize];
            self.parent[x as usize] = gp;
            x = gp;
        }
        x
    }

    /// Whether `a` and `b` are in one component.
    #[inline]
    pub fn connected(&mut self, a: u32, b: u32) -> bool {
        self.find(a) == self.find(b)
    }

    /// Whether `x` is connected to the start node.
    pub fn in_start(&self, x: u32) -> bool {
        self.find_frozen(x) == self.find_frozen(START)
    }

    /// Joins two nodes' components; marks the cells of a component that joins the start.
    pub fn union(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra == rb {
            return;
        }
        let rs = self.find(START);
        // Union by size; on ties the lower root wins, so the structure is deterministic.
        let (big, small) = if self.size[ra as usize] > self.size[rb as usize]
            || (self.size[ra as usize] == self.size[rb as usize] && ra < rb)
        {
            (ra, rb)
        } else {
            (rb, ra)
        };
        let joining = if rs == big {
            Some(small)
        } else if rs == small {
            Some(big)
        } else {
            None
        };
        if let Some(j) = joining {
            let mut x = j;
            loop {
                self.mark(x);
                x = self.next[x as usize];
                if x == j {
                    break;
                }
            }
        }
        self.parent[small as usize] = big;
        self.size[big as usize] += self.size[small as usize];
        self.next.swap(big as usize, small as usize);
        self.components -= 1;
    }

    /// Size of the start component.
    pub fn start_component_size(&self) -> usize {
        self.size[self.find_frozen(START) as usize] as usize
    }

    /// `(cell, node)` for every reached cell, if witnesses were kept.
    pub fn witnesses(&self) -> Option<Vec<(Cell, u32)>> {
        let w = self.witness.as_ref()?;
        Some(self.coverage.cells().map(|c| (c, w[c as usize])).collect())
    }

    /// Approximate heap bytes held.
    pub fn heap_bytes(&self) -> usize {
        self.q.capacity() * std::mem::size_of::<Config>()
            + self.tip.capacity() * 24
            + (self.cell.capacity()
                + self.parent.capacity()
                + self.size.capacity()
                + self.next.capacity())
                * 4
            + self.witness.as_ref().map_or(0, |w| w.capacity() * 4)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dexopt_common::coverage::cell;
    use dexopt_common::rng::Stream;

    #[test]
    fn coverage_equals_a_recount_after_random_unions() {
        let mut rng = Stream::new(&[71]);
        let goals = 5;
        let mut r = Roadmap::new(goals, 0, true);
        for i in 0..400 {
            let c = if rng.uniform() < 0.5 {
                NO_CELL
            } else {
                cell(rng.below(goals as u64) as u32, rng.below(320) as usize)
            };
            r.add([i as f64; 6], [0.0; 3], c);
        }
        for _ in 0..300 {
            let a = rng.below(400) as u32;
            let b = rng.below(400) as u32;
            r.union(a, b);
            // Oracle: recount the start component's cells from scratch.
            let mut cov = Coverage::new(goals);
            let mut members = 0;
            for x in 0..400u32 {
                if r.in_start(x) {
                    members += 1;
                    if r.cell[x as usize] != NO_CELL {
                        cov.mark(r.cell[x as usize]);
                    }
                }
            }
            assert_eq!(cov, r.coverage);
            assert_eq!(members, r.start_component_size());
        }
        let roots: std::collections::BTreeSet<u32> = (0..400).map(|x| r.find_frozen(x)).collect();
        assert_eq!(roots.len(), r.components());
        for (c, node) in r.witnesses().unwrap() {
            assert_eq!(r.cell[node as usize], c);
            assert!(r.in_start(node));
        }
    }
}
