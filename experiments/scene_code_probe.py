"""Which side of pi_ref fails: its frozen LM reading the true scene code, or its vision writing it.

    EMAC_JAX_PRETRAINED=<folder of tamp/> python experiments/scene_code_probe.py --scenes 128

For base models trained with the scene code (`--config.stage_a.scene_prefix=True`, `stage_b.align_steps`: the LM
read `envs.tabletop.text.scene_code` in stage A where the VLM has its visual tokens, and stage B taught each visual
token its code token's embedding), the VLM's LM is given, in place of the visual tokens, (a) the embeddings of the
true code ("code"), (b) the visual tokens of the image ("pixels": pi_ref as it acts), (c) the embeddings of the
tokens nearest the visual tokens ("read code"). Printed per split: how many code tokens the vision reads right and
how many scenes it reads whole, then for each input the embodied-VQA accuracy (q1-q4, the closed-set answers scored
as `agents.vqa` does) and the first step's agreement with the privileged expert (the command the LM scores highest
of the dictionary's, at each fresh scene's reset), by whether the task's block is covered. `--realign N` first
trains the vision side N more steps of the scene-code alignment (`pipeline.scene_alignment`, a pool of `--pool`
scenes): whether reading the code again brings the pixels' figures to the code's.
"""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402


def main(config, workdir, resume: bool = False, *, scenes: int = 128, seed: int = 9, per_scene: int = 4,
         realign: int = 0, pool: int = 512) -> dict:
    from emac_jax.agents import policy as pol
    from emac_jax.agents import vqa
    from emac_jax.agents.vqa_questions import sample_questions
    from emac_jax.envs.tabletop import experts, skills, text
    from emac_jax.experiments import harness, pipeline
    from emac_jax.losses import sequence_logprobs
    from emac_jax.nn.vlm import VLM
    from emac_jax.train.stages import nearest_tokens

    del resume
    pipeline.jax_setup()  # the compilation cache; full float32 on an accelerator, as the experiments
    envs, models, _, pi_ref = harness.build_pipeline(config, workdir)
    if realign:  # the vision side aligned again with the code (pipeline.scene_alignment) before the probe
        with config.unlocked():
            config.stage_a.scene_prefix = True
            config.stage_b.update(dict(align_steps=realign, align_pool=pool))
        pi_ref, m = pipeline.scene_alignment(config, envs, models, pi_ref, workdir)
        print(f"aligned again: {realign} steps of {config.stage_b.align_batch} scenes of a pool of {pool}: {m}")
    model, space, spec = models.vlm, envs.world.space, envs.spec
    ct, cl = envs.world.commands()
    fams = pipeline.vqa_families(config)
    out = {}
    for split, objects in (("id", tuple(config.env.id_objects)), ("ood", tuple(config.env.ood_objects))):
        senv = envs.train if split == "id" else envs.ood

        def one(key, senv=senv):
            k_reset, k_q = jax.random.split(key)
            s = senv.reset(k_reset)
            qs = sample_questions(senv, s, k_q, per_scene, families=fams)
            code = text.scene_code(s.pipeline_state, senv.info)
            return s, qs, code, experts.expert_action(senv, s)

        @jax.jit
        def probe(key, p):
            s, qs, code, oracle = jax.vmap(one)(jax.random.split(key, scenes))
            table = jnp.asarray(p["lm"]["embed_tokens"]["embedding"])
            vis = model.apply({"params": p}, s.obs.image, method=lambda m, i: m.project(m.image_features(i)))
            read = nearest_tokens(vis, table)
            inputs = {"code": table[code], "pixels": vis, "read code": table[read]}
            res = {"token": jnp.mean(read == code), "scene": jnp.mean(jnp.all(read == code, -1)),
                   # the colour slots (is the block there?) and the support slots of present blocks (where is it?)
                   "colour": jnp.mean(read[:, ::2] == code[:, ::2]),
                   "support": jnp.sum((read[:, 1::2] == code[:, 1::2]) & (code[:, ::2] > 0))
                   / jnp.maximum(jnp.sum(code[:, ::2] > 0), 1)}
            n, c = qs.candidates.shape[1:3]
            seq = jax.vmap(jax.vmap(jax.vmap(vqa.vqa_sequence, (None, None, None, 0, 0)), (None, 0, 0, 0, 0)),
                           (None, 0, 0, 0, 0))
            qt, qa, qr = seq(space, qs.tokens, qs.length, qs.candidates, qs.candidate_len)
            hist = jnp.zeros((spec.history_len, spec.action_len), jnp.int32)

            def agent_seq(obs, a):
                ex_ = pol.bc_example(spec, obs, hist, jnp.int32(0), ct[a], cl[a])
                return ex_.tokens, ex_.attention, ex_.response

            acts = jnp.arange(ct.shape[0])
            at, aa, ar = jax.vmap(lambda o: jax.vmap(lambda a: agent_seq(o, a))(acts))(s.obs)
            for name, v in inputs.items():
                def score(v1, t, a, r):
                    lg, _ = model.apply({"params": p}, jnp.broadcast_to(v1, (t.shape[0],) + v1.shape), t, a,
                                        method=VLM.logits_from_visual)
                    return sequence_logprobs(lg, t, r & a)

                lq = jax.vmap(score)(v, qt.reshape(scenes, n * c, -1), qa.reshape(scenes, n * c, -1),
                                     qr.reshape(scenes, n * c, -1)).reshape(scenes, n, c)
                lq = jnp.where(qs.candidate_len > 0, lq, -jnp.inf)
                res[f"{name} vqa"] = vqa.accuracy_by_family(jnp.argmax(lq, -1), qs, fams)
                la = jax.vmap(score)(v, at, aa, ar)
                la = jnp.where(cl[None] > 0, la, -jnp.inf)
                res[f"{name} first"] = jnp.argmax(la, -1)
            res["oracle"] = oracle
            res["task"] = s.info["task"]
            return res

        r = jax.device_get(probe(jax.random.key(seed + (split == "ood")), pi_ref))
        rows = np.asarray(senv.tasks.rows)[np.asarray(r["task"])]
        dtab = np.asarray(senv.dictionary.table)
        oracle = np.asarray(r["oracle"])
        clear = (dtab[oracle, 0] == skills.K["pick"]) & (dtab[oracle, 1] == rows[:, 1])
        print(f"[{split}] {scenes} scenes: code tokens read right {100 * r['token']:.1f}% (colour slots "
              f"{100 * r['colour']:.1f}%, present blocks' supports {100 * r['support']:.1f}%), whole scenes "
              f"{100 * r['scene']:.1f}%", flush=True)
        res = {k: float(r[k]) for k in ("token", "scene", "colour", "support")}
        for name in ("code", "pixels", "read code"):
            q = {f: round(100 * float(v), 1) for f, v in r[f"{name} vqa"].items()}
            first = np.asarray(r[f"{name} first"])
            agree = {case: round(100 * float(np.mean(first[m] == oracle[m])), 1)
                     for case, m in (("clear", clear), ("covered", ~clear)) if m.any()}
            print(f"[{split}] {name:>9}: VQA {q}; first step = the oracle's {agree} (scenes clear "
                  f"{int(clear.sum())}, covered {int((~clear).sum())})", flush=True)
            res[name] = {"vqa": q, "first": agree}
        out[split] = res
    return out


def cli(argv=None) -> dict:
    from emac_jax.experiments.cli import run_cli
    from emac_jax.experiments.configs.rt1_tamp import get_config

    return run_cli("scene_code_probe", get_config, main, argv, workdir="runs/rt1_tamp",
                   extra={"scenes": (128, "fresh scenes per split"), "seed": (9, "the scenes' key"),
                          "per_scene": (4, "VQA questions per scene"),
                          "realign": (0, "steps of scene-code alignment before the probe (0: none)"),
                          "pool": (512, "the alignment's pool of scenes")}, runs=False)


if __name__ == "__main__":
    cli()
