"""The participating media the tool models, by name (``--medium`` of train, run, bench, dehaze and synth).

    fog    one extinction σ_t for the direct signal and the back-scatter (Koschmieder; SPEC §1-2)
    water  separate extinctions of the direct signal σ_D and the back-scatter σ_B (SeaThru; SPEC §1)
"""

MEDIA = ("fog", "water")
