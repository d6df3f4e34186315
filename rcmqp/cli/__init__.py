"""The ``rcmqp`` command. Importing it picks a headless OpenGL backend for ``--video`` where no
display exists (before MuJoCo is imported; see :func:`rcmqp.sim.gl.default_gl_backend`)."""

from rcmqp.sim.gl import default_gl_backend

default_gl_backend()
