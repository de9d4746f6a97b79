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


def test_resume_at_any_position_continues_exactly_where_it_stopped():
    """Every resume point (mid-pass, on a pass boundary, per DDP rank): what was consumed before
    plus what the resumed sampler yields is the uninterrupted order, and nothing repeats. (Training
    resumes at step · batch · world positions, a multiple of the world size.)"""
    for world in (1, 2):
        for rank in range(world):
            full = list(ResumableSampler(7, 40, seed=5, rank=rank, world=world))
            for steps in (1, 3, 7, 10, 17):                       # 7 and 14: on a pass boundary
                consumed = steps * world                          # global positions already used
                resumed = list(ResumableSampler(7, 40, seed=5, rank=rank, world=world, start=consumed))
                done = consumed // world                          # this rank's share of them
                assert resumed == full[done:], (world, rank, consumed)
                assert len(resumed) == len(range(consumed + rank, 40, world))
    # Resuming does not replay the start: positions 3-5 and 0-2 of one pass hold different items.
    assert list(ResumableSampler(7, 40, seed=5, start=3))[:3] != list(ResumableSampler(7, 40, seed=5))[:3]


def test_training_resumes_the_data_order_at_the_checkpoint_step(monkeypatch):
    """PhysDepthModule.train_dataloader after on_load_checkpoint(global_step=k): the batches are
    those the uninterrupted run draws from step k on (start = k · batch size · world size), on
    every rank. (Imports Lightning: a few seconds on a cold machine, paid once per session.)"""
    from types import SimpleNamespace

    from physdepth.config import Config
    from physdepth.models.physdepth import model_config
    from physdepth.training.module import PhysDepthModule
    size, steps, bs = 10, 9, 3
    cfg = Config()
    cfg.model = model_config("tiny", use_ppm=False)
    cfg.data.batch_size, cfg.data.num_workers, cfg.train.max_steps = bs, 0, steps
    for world, rank in ((1, 0), (2, 1)):
        module = PhysDepthModule(cfg.to_dict())
        monkeypatch.setattr(module, "_dataset", lambda split, with_sources, n: list(range(size)))
        module._trainer = SimpleNamespace(world_size=world, global_rank=rank)   # no Trainer needed
        fresh = list(module.train_dataloader().batch_sampler)
        full = list(ResumableSampler(size, steps * bs * world, seed=cfg.train.seed, rank=rank, world=world))
        assert fresh == [full[i:i + bs] for i in range(0, len(full), bs)]
        module.on_load_checkpoint({"global_step": 4})
        resumed = list(module.train_dataloader().batch_sampler)
        assert resumed == fresh[4:], (world, rank)
