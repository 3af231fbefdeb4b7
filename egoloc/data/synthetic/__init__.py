"""A synthetic egocentric world written in the Ego4D formats, with full ground truth.

Modules, one per stage: :mod:`~egoloc.data.synthetic.textures` (procedural textures),
:mod:`~egoloc.data.synthetic.scene` (rooms, furniture, objects, look-alikes),
:mod:`~egoloc.data.synthetic.trajectory` (egocentric camera paths),
:mod:`~egoloc.data.synthetic.render` (the CPU ray caster and sensor effects),
:mod:`~egoloc.data.synthetic.queries` (visual queries from rendered visibility),
:mod:`~egoloc.data.synthetic.moves` (objects the wearer carries elsewhere during a clip),
:mod:`~egoloc.data.synthetic.settings` (what a world is made of, the difficulty presets),
:mod:`~egoloc.data.synthetic.cameras` (the clip camera, its sensor effects, the rendering
viewpoints), :mod:`~egoloc.data.synthetic.annotations` (the Ego4D annotation files),
:mod:`~egoloc.data.synthetic.export` (:func:`generate_world`, the dataset writer),
:mod:`~egoloc.data.synthetic.truth` (the ground truth, written and read back),
:mod:`~egoloc.data.synthetic.cli` (``egoloc synth``) and
:mod:`~egoloc.data.synthetic.preview` (``egoloc show-world``).
"""
