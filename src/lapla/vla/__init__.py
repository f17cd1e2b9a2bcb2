"""The LaPla VLA: an Emu3 backbone with LoRA, latent-aligned planning through the frozen prior.

backbone.py (Emu3: tiny embedded or a local checkpoint), tokenizer.py, sequence.py (X = [V, A, N,
P, Q]), heads.py (phi_hist/phi_fut, perturbations, cumsum decoding, headings, BoN loss, selection),
policies.py (the registry: what each vla.variant builds), model.py (LaPlaModel: M3, M3_no_vqa),
m2_trainable_decoder.py (M2), m1_mlp.py (M1), ar_tokens.py (the AutoVLA-style baseline),
data.py, module.py (the LightningModules, validation), train.py (fit_vla: the stage's job, checkpoints,
resume, the camera check), emu3.py (the backbone adapter), planner.py (export and
:class:`Planner`).
"""
