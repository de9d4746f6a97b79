from physdepth.data.sampler import ResumableSampler


def test_resume_continues_the_same_order():
    full = list(ResumableSampler(10, 37, seed=3))
    assert len(full) == 37
    resumed = list(ResumableSampler(10, 37, seed=3, start=12))
    assert resumed == full[12:]


def test_every_pass_is_a_permutation_and_passes_differ():
    order = list(ResumableSampler(10, 30, seed=1))
    passes = [order[i:i + 10] for i in range(0, 30, 10)]
    assert all(sorted(p) == list(range(10)) for p in passes)
    assert passes[0] != passes[1]


def test_ranks_split_positions_without_overlap():
    a = list(ResumableSampler(8, 16, seed=0, rank=0, world=2))
    b = list(ResumableSampler(8, 16, seed=0, rank=1, world=2))
    full = list(ResumableSampler(8, 16, seed=0))
    assert a == full[0::2] and b == full[1::2]
