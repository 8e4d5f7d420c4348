"""The ICT-FaceKit face model (USC ICT, MIT license): its data (:mod:`facekit`), the compact copy that
ships with the package and the command that rebuilds it (:mod:`build`)."""
