//! The ranks of one job: processes (or threads) that run the same stage on shares of its data
//! and exchange what the stage's exact single-process arithmetic needs (issue 20). A stage
//! that supports ranks gets its [`Comm`] through [`crate::StageCtx::comm`]; see the learning
//! library's `learn::ranks` for how the S-SVM uses it.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Barrier, Mutex};

/// A transport between the ranks of one training. Every method is collective: every rank
/// calls it, in the same order.
pub trait Comm: Send + Sync {
    /// This rank, 0-based.
    fn rank(&self) -> usize;
    /// The number of ranks.
    fn size(&self) -> usize;
    /// Every rank's `mine`, in rank order.
    fn all_gather(&self, mine: &[u8]) -> Vec<Vec<u8>>;
    /// Bytes this rank has sent so far.
    fn sent(&self) -> u64 {
        0
    }
}

impl std::fmt::Debug for dyn Comm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "rank {} of {}", self.rank(), self.size())
    }
}

/// One process: nothing to exchange.
#[derive(Debug, Clone, Copy, Default)]
pub struct Solo;

impl Comm for Solo {
    fn rank(&self) -> usize {
        0
    }
    fn size(&self) -> usize {
        1
    }
    fn all_gather(&self, mine: &[u8]) -> Vec<Vec<u8>> {
        vec![mine.to_vec()]
    }
}

/// Ranks that are threads of one process: each thread takes one of [`Group::members`].
#[derive(Debug)]
pub struct Group {
    slots: Mutex<Vec<Vec<u8>>>,
    barrier: Barrier,
    sent: Vec<AtomicU64>,
}

impl Group {
    /// The `n` ranks of a new group, rank 0 first: one for each thread.
    pub fn members(n: usize) -> Vec<Member> {
        let group = Arc::new(Self {
            slots: Mutex::new(vec![Vec::new(); n]),
            barrier: Barrier::new(n),
            sent: (0..n).map(|_| AtomicU64::new(0)).collect(),
        });
        (0..n)
            .map(|rank| Member {
                group: Arc::clone(&group),
                rank,
            })
            .collect()
    }
}

/// One rank of a [`Group`].
#[derive(Debug)]
pub struct Member {
    group: Arc<Group>,
    rank: usize,
}

impl Comm for Member {
    fn rank(&self) -> usize {
        self.rank
    }
    fn size(&self) -> usize {
        self.group.sent.len()
    }
    fn all_gather(&self, mine: &[u8]) -> Vec<Vec<u8>> {
        let g = &self.group;
        g.slots.lock().unwrap_or_else(|e| e.into_inner())[self.rank] = mine.to_vec();
        g.sent[self.rank].fetch_add(mine.len() as u64, Ordering::Relaxed);
        g.barrier.wait();
        let all = g.slots.lock().unwrap_or_else(|e| e.into_inner()).clone();
        // Nobody writes the next round's slot before everyone has read this one.
        g.barrier.wait();
        all
    }
    fn sent(&self) -> u64 {
        self.group.sent[self.rank].load(Ordering::Relaxed)
    }
}

/// How this process was launched: the rank and size an MPI launcher (`mpirun`, `srun`) gave
/// it through the environment, if any — read without MPI, so that a build without MPI can say
/// what to do when it is launched as one of several ranks.
pub fn launched_as() -> Option<(usize, usize)> {
    let get = |k: &str| {
        std::env::var(k)
            .ok()
            .and_then(|v| v.trim().parse::<usize>().ok())
    };
    for (rank, size) in [
        ("OMPI_COMM_WORLD_RANK", "OMPI_COMM_WORLD_SIZE"),
        ("PMIX_RANK", "PMIX_SIZE"),
        ("PMI_RANK", "PMI_SIZE"),
        ("MV2_COMM_WORLD_RANK", "MV2_COMM_WORLD_SIZE"),
    ] {
        if let (Some(r), Some(s)) = (get(rank), get(size)) {
            return Some((r, s));
        }
    }
    None
}

/// The MPI world as a [`Comm`] (the `mpi` feature: the `mpi` crate over the system's OpenMPI
/// or MPICH).
#[cfg(feature = "mpi")]
pub mod mpi_world {
    use std::sync::atomic::{AtomicU64, Ordering};

    use mpi::datatype::PartitionMut;
    use mpi::traits::Communicator;
    use mpi::traits::CommunicatorCollectives;

    use super::Comm;

    /// MPI's world communicator; MPI is finalised when this is dropped.
    pub struct World {
        _universe: mpi::environment::Universe,
        rank: usize,
        size: usize,
        sent: AtomicU64,
    }

    impl std::fmt::Debug for World {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.debug_struct("World")
                .field("rank", &self.rank)
                .field("size", &self.size)
                .finish()
        }
    }

    impl World {
        /// Initialise MPI (calls from any thread, one at a time).
        ///
        /// # Errors
        /// When MPI was initialised already or refuses the threading level.
        pub fn init() -> Result<Self, String> {
            let (universe, threading) = mpi::initialize_with_threading(mpi::Threading::Serialized)
                .ok_or("MPI was initialised already in this process")?;
            if threading < mpi::Threading::Serialized {
                return Err(format!(
                    "the MPI library offers thread level {threading:?}; affmap needs \
                     Serialized (calls from any thread, one at a time): use an MPI built with \
                     thread support (Debian's OpenMPI and MPICH are)"
                ));
            }
            let w = universe.world();
            Ok(Self {
                rank: usize::try_from(w.rank()).unwrap_or(0),
                size: usize::try_from(w.size()).unwrap_or(1),
                _universe: universe,
                sent: AtomicU64::new(0),
            })
        }
    }

    impl Comm for World {
        fn rank(&self) -> usize {
            self.rank
        }
        fn size(&self) -> usize {
            self.size
        }
        fn all_gather(&self, mine: &[u8]) -> Vec<Vec<u8>> {
            let world = mpi::topology::SimpleCommunicator::world();
            let len = i32::try_from(mine.len()).expect("one rank's message under 2 GiB");
            let mut lens = vec![0i32; self.size];
            world.all_gather_into(&len, &mut lens[..]);
            let mut displs = Vec::with_capacity(self.size);
            let mut total: i64 = 0;
            for l in &lens {
                displs.push(i32::try_from(total).expect("a gather under 2 GiB"));
                total += i64::from(*l);
            }
            let total = usize::try_from(total).expect("a gather under 2 GiB");
            // Never hand MPI an empty slice's dangling pointer: OpenMPI reads the address 1 as
            // MPI_IN_PLACE. A one-byte allocation gives empty buffers a real address.
            let mut buf = vec![0u8; total.max(1)];
            let one = [0u8; 1];
            let send = if mine.is_empty() { &one[..0] } else { mine };
            {
                let mut part = PartitionMut::new(&mut buf[..total], &lens[..], &displs[..]);
                world.all_gather_varcount_into(send, &mut part);
            }
            self.sent.fetch_add(mine.len() as u64, Ordering::Relaxed);
            let mut out = Vec::with_capacity(self.size);
            for (d, l) in displs.iter().zip(&lens) {
                let (d, l) = (*d as usize, *l as usize);
                out.push(buf[d..d + l].to_vec());
            }
            out
        }
        fn sent(&self) -> u64 {
            self.sent.load(Ordering::Relaxed)
        }
    }
}
