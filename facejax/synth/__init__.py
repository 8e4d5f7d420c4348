"""What turns a face model into scenes and datasets: head scenes (``head``: eyes, teeth, hair, shoulders,
backdrop), the image dataset builders (``datasets``), the per-model training-data builders
(``training_data``) and region / anatomy helpers (``regions``). Every builder takes a face model through
:class:`facejax.data.face_model.FaceModel` (SynthFaceDB by default)."""
