"""Batched forward kinematics of the URDF chain (pytorch-kinematics), the head held still.

The chain, its fixed offsets and its joint axes come from `pytorch_kinematics.build_chain_from_urdf`.
Joints that are not inferred (the head at HEAD_POSE, LWristYaw at 0) are folded into constant
transforms once, and so is the reference frame; a call is then a handful of batched 4x4
products, with an analytic backward pass (the joint twists), which is several times cheaper
than the generic tree traversal with autograd at batch 1 and gives the same transforms
(tests/test_silhouette.py checks it against `chain.forward_kinematics` and PyBullet).
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, NamedTuple, Sequence

import numpy as np
import torch

from pixelai.constants import HEAD_POSE, JOINT_NAMES

from .camera import CAMERA_LINK


class ArmPose(NamedTuple):
    """Frames of one kinematics call, each a homogeneous transform (frame -> reference frame).

    links: (B, L, 4, 4), in the order of ArmKinematics.links.
    camera: (B, 4, 4), the camera frame.
    """

    links: torch.Tensor
    camera: torch.Tensor


def build_chain(urdf=None):
    """The pytorch-kinematics chain (float64, CPU) of the URDF (default: the project's NAO)."""
    import pytorch_kinematics as pk

    from .assets import urdf_path

    path = Path(urdf) if urdf is not None else urdf_path()
    if not path.is_file():
        raise FileNotFoundError(f"Expected a URDF file; got {path}")
    return pk.build_chain_from_urdf(path.read_bytes()).to(dtype=torch.float64)


def _skew4(axis: np.ndarray) -> np.ndarray:
    """(4, 4) homogeneous cross-product matrix of a unit axis (zero last row and column)."""
    x, y, z = axis
    k = np.zeros((4, 4))
    k[:3, :3] = [[0, -z, y], [z, 0, -x], [-y, x, 0]]
    return k


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """(4, 4) rotation by angle (rad) about a unit axis (Rodrigues)."""
    k = _skew4(axis)
    return np.eye(4) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


class ArmKinematics(torch.nn.Module):
    """Transforms of the chosen links and of the camera frame as functions of mu.

    links: names of the link frames to return (e.g. the links with visual solids).
    urdf: URDF path (default: the project's NAO).
    joint_names: the joints in the columns of mu (default JOINT_NAMES).
    fixed: angles (rad) of the other revolute joints; joints missing here are held at 0
        (default: HEAD_POSE, so the wrist is at 0).
    camera_link: name of the camera frame.
    reference: the frame the transforms are expressed in: None for the URDF root (the world),
        or a frame whose pose does not depend on mu, such as camera_link (then `camera` is
        the identity).

    forward(mu): mu (B, n) rad, float32 or float64, on the module's device -> ArmPose in mu's dtype.
    anchors: per output (links, then the camera) (r, C) with frame = (frame right after rotation
    r) @ C, or (None, C) for a constant frame; axes: (R, 3) each rotation's axis in its own frame
    (both float64 numpy).
    The constants are float32 buffers like any module's; `.double()` computes in float64 on
    those float32-rounded constants.
    """

    def __init__(self, links: Sequence[str], *, urdf=None, joint_names: Sequence[str] = JOINT_NAMES,
                 fixed: Mapping[str, float] | None = None, camera_link: str = CAMERA_LINK,
                 reference: str | None = None):
        super().__init__()
        chain = build_chain(urdf)
        fixed = dict(HEAD_POSE if fixed is None else fixed)
        movable = chain.get_joint_parameter_names()
        frames = list(chain.frame_to_idx)
        for kind, names in (("joint", list(joint_names) + list(fixed)), ("frame", list(links) + [camera_link])):
            valid = movable if kind == "joint" else frames
            unknown = [n for n in names if n not in valid]
            if unknown:
                raise ValueError(f"Expected {kind} names of the chain ({valid}); got unknown {unknown}")
        overlap = sorted(set(joint_names) & set(fixed))
        if overlap:
            raise ValueError(f"Expected joints either in joint_names or in fixed; got both for {overlap}")
        if reference is not None and reference not in frames:
            raise ValueError(f"Expected reference None or a frame of the chain ({frames}); got {reference!r}")
        self.links = tuple(links)
        self.joint_names = tuple(joint_names)
        self.camera_link = camera_link
        self.reference = reference

        targets = list(self.links) + [camera_link]
        root = np.eye(4)
        if reference is not None:
            world = self._compile(chain, [reference], fixed, root)[0]
            ref = world[chain.frame_to_idx[reference]]
            if not isinstance(ref, np.ndarray):
                raise ValueError(f"Expected a reference frame independent of {self.joint_names}; got {reference!r}")
            root = np.linalg.inv(ref)
        world, program, constants, skews, columns = self._compile(chain, targets, fixed, root)
        self._outputs = tuple(world[chain.frame_to_idx[t]] for t in targets)
        fixed_frames = [w for w in self._outputs if isinstance(w, np.ndarray)]
        # Which rotation moves which output: rotation r (at step rotation_steps[r]) moves every
        # output whose chain of parent steps passes through that step.
        self._rotation_steps = tuple(i for i, step in enumerate(program) if step[2] is not None)
        moves = np.zeros((len(skews), len(targets)))
        for f, w in enumerate(self._outputs):
            i = w[1] if isinstance(w, tuple) else None
            while i is not None:
                if program[i][2] is not None:
                    moves[program[i][2], f] = 1.0
                i = program[i][0]
        # Each output as (rotation r, C): frame = (frame right after rotation r) @ C, or (None, C)
        # for a frame that no rotation moves.
        anchors = []
        for w in self._outputs:
            if isinstance(w, np.ndarray):
                anchors.append((None, w))
                continue
            i, c = w[1], np.eye(4)
            while program[i][2] is None:  # a constant step after its parent step
                if program[i][1] is not None:
                    c = constants[program[i][1]] @ c
                i = program[i][0]
            anchors.append((program[i][2], c))
        self.anchors = tuple(anchors)
        self.axes = np.array([[k[2, 1], k[0, 2], k[1, 0]] for k in skews]).reshape(-1, 3)
        self._rotation_program = self._rotation_steps[-1] + 1 if self._rotation_steps else 0  # steps rotations need

        def buffer(arrays, shape):
            return torch.tensor(np.array(arrays, dtype=np.float64).reshape(shape))

        skew = np.array(skews, dtype=np.float64).reshape(-1, 4, 4)
        # A rotation step's constant C and rotation R(q) are one local transform
        # C R(q) = C + sin(q) C K + (1 - cos(q)) C K^2 (Rodrigues, K = [axis]x), made for all
        # rotations at once; the other steps multiply by their constant alone.
        pre = np.array([constants[c] if c is not None else np.eye(4) for _, c, r in program if r is not None])
        pre = pre.reshape(-1, 4, 4)
        self._program = tuple((parent, None if r is not None else c, r) for parent, c, r in program)
        self.register_buffer("constants", buffer(constants, (-1, 4, 4)))
        self.register_buffer("local", torch.tensor(np.stack([pre, pre @ skew, pre @ skew @ skew], axis=1)))
        self.register_buffer("fixed_frames", buffer(fixed_frames, (-1, 4, 4)))
        self.register_buffer("skew", torch.tensor(skew))
        self.register_buffer("columns", torch.tensor(columns, dtype=torch.long))
        self._in_order = columns == list(range(len(self.joint_names)))  # rotation r turns column r
        self.register_buffer("moves", torch.tensor(moves))
        self.float()

    def _compile(self, chain, targets, fixed, root):
        """Turn the root-to-target paths into steps world[f] = world[parent] @ C[f] @ R(q_j).

        Returns (world, program, constants, skews, columns): world maps a frame index to its
        constant (4, 4) transform or to ("step", i); program step i is (parent step or None,
        constant slot or None, rotation slot or None); skews[r] is the (4, 4) cross-product
        matrix of rotation r's axis and columns[r] its column of mu.
        """
        needed = sorted({int(i) for t in targets for i in chain.parents_indices[chain.frame_to_idx[t]]})
        eye = np.eye(4)
        world, program, constants, skews, columns = {}, [], [], [], []
        for f in needed:  # frame indices are breadth-first: parents come first
            path = [int(i) for i in chain.parents_indices[f]]
            frame = chain.find_frame(chain.idx_to_frame[f])
            joint = frame.joint
            if joint.joint_type == "prismatic":
                raise ValueError(f"Expected revolute or fixed joints; got prismatic joint {joint.name!r}")
            offset = eye
            for part in (frame.link.offset, joint.offset):
                if part is not None:
                    offset = offset @ part.get_matrix()[0].cpu().numpy()
            variable = joint.joint_type == "revolute" and joint.name in self.joint_names
            if joint.joint_type == "revolute" and not variable:
                offset = offset @ _rotation(joint.axis.cpu().numpy(), float(fixed.get(joint.name, 0.0)))
            base = root if len(path) == 1 else world[path[-2]]
            if isinstance(base, np.ndarray):
                if not variable:
                    world[f] = base @ offset
                    continue
                parent_step, constant = None, base @ offset
            else:
                parent_step, constant = base[1], offset
            slot = None
            if parent_step is None or not np.allclose(constant, eye, rtol=0, atol=1e-15):
                slot = len(constants)
                constants.append(constant)
            rotation = None
            if variable:
                rotation = len(skews)
                skews.append(_skew4(joint.axis.cpu().numpy()))
                columns.append(self.joint_names.index(joint.name))
            world[f] = ("step", len(program))
            program.append((parent_step, slot, rotation))
        return world, program, constants, skews, columns

    def forward(self, mu: torch.Tensor) -> ArmPose:
        if mu.ndim != 2 or mu.shape[1] != len(self.joint_names):
            raise ValueError(f"Expected mu of shape (B, {len(self.joint_names)}) for {self.joint_names}; "
                             f"got shape {tuple(mu.shape)}")
        frames = _ChainTransforms.apply(mu, self)  # (B, L + 1, 4, 4)
        return ArmPose(frames[:, :-1], frames[:, -1])

    def _evaluate(self, mu: torch.Tensor, *, outputs: bool = True):
        """The output frames (B, L + 1, 4, 4) (None unless `outputs`) and the frames right after
        each rotation (B, R, 4, 4)."""
        dtype = mu.dtype
        b = mu.shape[0]
        constants = self.constants.to(dtype)
        local = self.local.to(dtype)  # (R, 3, 4, 4): C, C K, C K^2
        angles = (mu if self._in_order else mu[:, self.columns])[:, :, None, None]  # (B, R, 1, 1)
        locals_ = torch.addcmul(torch.addcmul(local[:, 0], torch.sin(angles), local[:, 1]),
                                torch.rsub(torch.cos(angles), 1), local[:, 2])  # (B, R, 4, 4)
        values = []
        for parent_slot, pre_slot, joint_slot in self._program if outputs else self._program[:self._rotation_program]:
            if joint_slot is not None:
                t = locals_[:, joint_slot]
                if parent_slot is not None:
                    t = torch.bmm(values[parent_slot], t)
            else:  # a constant after a parent step: (B * 4, 4) rows times the constant
                t = values[parent_slot].reshape(-1, 4).mm(constants[pre_slot]).view(b, 4, 4)
            values.append(t)
        joints = [values[i] for i in self._rotation_steps]
        joints = torch.stack(joints, dim=1) if joints else mu.new_empty(b, 0, 4, 4)
        if not outputs:
            return None, joints
        fixed = iter(self.fixed_frames.to(dtype))
        frames = [values[w[1]] if isinstance(w, tuple) else next(fixed).expand(b, 4, 4) for w in self._outputs]
        return torch.stack(frames, dim=1), joints

    def _backward(self, frames: torch.Tensor, joints: torch.Tensor, grad_frames: torch.Tensor) -> torch.Tensor:
        """d loss / d mu (B, n) from d loss / d frames, given `_evaluate`'s (frames, joints).

        For a revolute joint with world axis w through the origin o of the frame it rotates,
        every frame T after it changes as dT/dq = Omega T, Omega = [[w]x, -[w]x o; 0, 0], so
        d loss / dq = <Omega, sum over the moved frames of G T^T> (G = d loss / dT).
        """
        dtype = frames.dtype
        b = frames.shape[0]
        products = torch.bmm(grad_frames.reshape(-1, 4, 4), frames.reshape(-1, 4, 4).transpose(1, 2))
        moved = torch.matmul(self.moves.to(dtype), products.view(b, -1, 16)).view(b, -1, 4, 4)  # (B, R, 4, 4)
        rot, origin = joints[..., :3, :3], joints[..., :3, 3:]
        w = rot @ self.skew[:, :3, :3].to(dtype) @ rot.transpose(-1, -2)  # [axis in the reference]x
        grad_r = (w * moved[..., :3, :3]).sum((-1, -2)) - ((w @ origin) * moved[..., :3, 3:]).sum((-1, -2))
        if self._in_order:
            return grad_r
        grad_mu = grad_r.new_zeros(b, len(self.joint_names))
        grad_mu[:, self.columns] = grad_r
        return grad_mu


class _ChainTransforms(torch.autograd.Function):
    """Output frames of ArmKinematics with the analytic backward pass (ArmKinematics._backward)."""

    @staticmethod
    def forward(ctx, mu, module: ArmKinematics):
        frames, joints = module._evaluate(mu)
        ctx.save_for_backward(frames, joints)
        ctx.module = module
        return frames

    @staticmethod
    def backward(ctx, grad_frames):
        frames, joints = ctx.saved_tensors
        return ctx.module._backward(frames, joints, grad_frames), None
