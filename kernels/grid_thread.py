"""What a thread of the two gather passes does (kernels/grid_step.py): one mass, in any layout, or several down a
column in tiles, reading the positions as kernels/grid_mass.py's funcs do and writing its masses' x and v.
"""


import functools
from typing import Any

import warp as wp

from .grid_mass import (advance_func, position_func, provot_mean_func, provot_mean_two_step_func, state_access_funcs,
                        vec6)
from .stencil import pinned_func, stencil_inside, vector_type


@functools.cache
def verlet_step_func(dtype, has_pins: bool, advance, flat: bool, split: bool):
    """``step(xs, c, stride, m, px, py, nw, nh, copy, ..., v_in) -> (x, v)``: the Verlet pass's result at mass
    (px, py) of ``copy``, state index ``m``, its position read from ``xs`` at ``c`` (rows ``stride`` apart) with
    ``advance`` (an :func:`advance_func` reading ``xs`` as ``flat`` says); ``split``: a forward layout, whose global
    arrays are read through their pointers (:func:`position_func`)."""
    vec3 = vector_type(dtype)
    is_pinned = pinned_func(has_pins)
    position = position_func(dtype, flat, split and not flat)
    read = state_access_funcs(dtype, split)[0]

    @wp.func
    def step(xs: Any, c: int, stride: int, m: int, px: int, py: int, nw: int, nh: int, copy: int,
             rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype), pinned: wp.array(dtype=wp.int32),
             ks: wp.array(dtype=dtype), damping: wp.array(dtype=dtype), mass: wp.array(dtype=dtype), gravity: vec3,
             dt: dtype, plane_point: vec3, plane_normal: vec3, plane_offset: dtype,
             plane_friction: wp.array(dtype=dtype), sphere_origin: vec3, sphere_radius: dtype,
             sphere_friction: wp.array(dtype=dtype), v_in: wp.array(dtype=vec3)):
        i = py * nw + px
        xi = position(xs, c)
        if is_pinned(pinned, i) != 0:
            return xi, vec3(dtype(0.0))
        return advance(xs, c, stride, xi, read(v_in, m), px, py, nw, nh, i, copy, rest_length, rest_uniform, ks,
                       damping, mass, gravity, dt, plane_point, plane_normal, plane_offset, plane_friction,
                       sphere_origin, sphere_radius, sphere_friction)

    return step


@functools.cache
def verlet_mass_func(dtype, directions: tuple[int, ...], uniform_rest: bool, has_pins: bool, plane: bool,
                     sphere: bool, flat: bool, split: bool, reciprocal_root: bool = False):
    """``verlet_mass(xs, c, stride, px, py, nw, nh, copy, ...)``: the Verlet pass at mass (px, py) of ``copy``, its
    position read from ``xs`` at ``c`` (as :func:`advance_func` reads them, ``split`` as it says); writes its x and
    v."""
    vec3 = vector_type(dtype)
    advance = advance_func(dtype, directions, uniform_rest, plane, sphere, flat, split, direct=split and not flat,
                           reciprocal_root=reciprocal_root)
    step = verlet_step_func(dtype, has_pins, advance, flat, split)
    write = state_access_funcs(dtype, split)[1]

    @wp.func
    def verlet_mass(xs: Any, c: int, stride: int, px: int, py: int, nw: int, nh: int, copy: int,
                    rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype), pinned: wp.array(dtype=wp.int32),
                    ks: wp.array(dtype=dtype), damping: wp.array(dtype=dtype), mass: wp.array(dtype=dtype),
                    gravity: vec3, dt: dtype, plane_point: vec3, plane_normal: vec3, plane_offset: dtype,
                    plane_friction: wp.array(dtype=dtype), sphere_origin: vec3, sphere_radius: dtype,
                    sphere_friction: wp.array(dtype=dtype), v_in: wp.array(dtype=vec3), x_out: wp.array(dtype=vec3),
                    v_out: wp.array(dtype=vec3)):
        m = copy * nw * nh + py * nw + px
        x, v = step(xs, c, stride, m, px, py, nw, nh, copy, rest_length, rest_uniform, pinned, ks, damping, mass,
                    gravity, dt, plane_point, plane_normal, plane_offset, plane_friction, sphere_origin,
                    sphere_radius, sphere_friction, v_in)
        write(x_out, m, x)
        write(v_out, m, v)

    return verlet_mass


@functools.cache
def provot_step_func(dtype, has_pins: bool, provot_mean, flat: bool, split: bool):
    """``step(xs, c, stride, px, py, nw, nh, rest_length, rest_uniform, pinned) -> (x, delta)``: the Provot pass's
    position at mass (px, py), read from ``xs`` at ``c`` (rows ``stride`` apart; ``flat`` and ``split`` as in
    :func:`verlet_step_func`) with ``provot_mean`` (a :func:`provot_mean_func` form), and its correction (zero for
    a pinned mass)."""
    vec3 = vector_type(dtype)
    is_pinned = pinned_func(has_pins)
    position = position_func(dtype, flat, split and not flat)

    @wp.func
    def step(xs: Any, c: int, stride: int, px: int, py: int, nw: int, nh: int, rest_length: wp.array2d(dtype=dtype),
             rest_uniform: vec6(dtype), pinned: wp.array(dtype=wp.int32)):
        i = py * nw + px
        xi = position(xs, c)
        if is_pinned(pinned, i) != 0:
            return xi, vec3(dtype(0.0))
        delta = provot_mean(xs, c, stride, xi, px, py, nw, nh, i, rest_length, rest_uniform, pinned)
        return xi + delta, delta

    return step


@functools.cache
def provot_write_func(dtype, split: bool, v_in_place: bool):
    """``write_mass(m, x, delta, v_in, x_out, v_out)``: the Provot pass's writes at state index ``m``, x and v
    corrected by ``delta``. ``v_in_place``: ``v_out`` is ``v_in``, and only a corrected mass's v is read and
    written (a mass's v is its own: no neighbour reads it); most masses need no correction, so the pass mostly
    moves x alone."""
    vec3 = vector_type(dtype)
    read, write = state_access_funcs(dtype, split)

    @wp.func
    def write_mass(m: int, x: vec3, delta: vec3, v_in: wp.array(dtype=vec3), x_out: wp.array(dtype=vec3),
                   v_out: wp.array(dtype=vec3)):
        write(x_out, m, x)
        if wp.static(v_in_place):
            if delta[0] != dtype(0.0) or delta[1] != dtype(0.0) or delta[2] != dtype(0.0):
                write(v_out, m, read(v_out, m) + delta)
        else:
            write(v_out, m, read(v_in, m) + delta)

    return write_mass


@functools.cache
def provot_mass_func(dtype, uniform_rest: bool, has_pins: bool, flat: bool, split: bool, v_in_place: bool = False):
    """``provot_mass(xs, c, stride, px, py, nw, nh, copy, rest_length, rest_uniform, pinned, v_in, x_out, v_out)``:
    the Provot pass at mass (px, py) of ``copy``, positions read (and ``split``) as in :func:`verlet_mass_func`,
    written as :func:`provot_write_func` says."""
    vec3 = vector_type(dtype)
    provot_mean = provot_mean_func(dtype, uniform_rest, has_pins, flat, split, direct=split and not flat)
    step = provot_step_func(dtype, has_pins, provot_mean, flat, split)
    write_mass = provot_write_func(dtype, split, v_in_place)

    @wp.func
    def provot_mass(xs: Any, c: int, stride: int, px: int, py: int, nw: int, nh: int, copy: int,
                    rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype), pinned: wp.array(dtype=wp.int32),
                    v_in: wp.array(dtype=vec3), x_out: wp.array(dtype=vec3), v_out: wp.array(dtype=vec3)):
        x, delta = step(xs, c, stride, px, py, nw, nh, rest_length, rest_uniform, pinned)
        write_mass(copy * nw * nh + py * nw + px, x, delta, v_in, x_out, v_out)

    return provot_mass


@functools.cache
def verlet_column_func(dtype, directions: tuple[int, ...], uniform_rest: bool, has_pins: bool, plane: bool,
                       sphere: bool, reciprocal_root: bool, column: int):
    """``verlet_column(xs, c, px, py, nw, nh, copy, ...)``: the Verlet pass at the ``column`` masses (px, py),
    (px, py + 1), ... of ``copy`` that are in the grid, the first at state index ``c``, the state's arrays read and
    written directly (forward layouts in tiles, :func:`mass_of_thread_func`).

    All of them are advanced before any is written, and where every one has all its neighbours in the grid they
    take the interior form together: with no write and no branch between them, the compiler reads once each
    position their stencils share (18 positions for two masses, against 13 for one), and the thread's index
    arithmetic is shared too. The arithmetic is :func:`advance_func`'s, so the result is the one-mass layouts' bit
    for bit."""
    vec3 = vector_type(dtype)
    rows = wp.types.matrix(shape=(column, 3), dtype=dtype)
    write = state_access_funcs(dtype, True)[1]
    edge, inner = (verlet_step_func(dtype, has_pins, advance_func(dtype, directions, uniform_rest, plane, sphere,
                                                                  interior=interior, direct=True,
                                                                  reciprocal_root=reciprocal_root), False, True)
                   for interior in (False, True))

    @wp.func
    def verlet_column(xs: wp.array(dtype=vec3), c: int, px: int, py: int, nw: int, nh: int, copy: int,
                      rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype), pinned: wp.array(dtype=wp.int32),
                      ks: wp.array(dtype=dtype), damping: wp.array(dtype=dtype), mass: wp.array(dtype=dtype),
                      gravity: vec3, dt: dtype, plane_point: vec3, plane_normal: vec3, plane_offset: dtype,
                      plane_friction: wp.array(dtype=dtype), sphere_origin: vec3, sphere_radius: dtype,
                      sphere_friction: wp.array(dtype=dtype), v_in: wp.array(dtype=vec3),
                      x_out: wp.array(dtype=vec3), v_out: wp.array(dtype=vec3)):
        x_new = rows()
        v_new = rows()
        if stencil_inside(px, py, nw, nh) and stencil_inside(px, py + wp.static(column - 1), nw, nh):
            for m in range(wp.static(column)):
                x, v = inner(xs, c + m * nw, nw, c + m * nw, px, py + m, nw, nh, copy, rest_length, rest_uniform,
                             pinned, ks, damping, mass, gravity, dt, plane_point, plane_normal, plane_offset,
                             plane_friction, sphere_origin, sphere_radius, sphere_friction, v_in)
                x_new[m] = x
                v_new[m] = v
        else:
            for m in range(wp.static(column)):
                if py + m < nh:
                    x, v = edge(xs, c + m * nw, nw, c + m * nw, px, py + m, nw, nh, copy, rest_length,
                                rest_uniform, pinned, ks, damping, mass, gravity, dt, plane_point, plane_normal,
                                plane_offset, plane_friction, sphere_origin, sphere_radius, sphere_friction, v_in)
                    x_new[m] = x
                    v_new[m] = v
        for m in range(wp.static(column)):
            if py + m < nh:
                write(x_out, c + m * nw, x_new[m])
                write(v_out, c + m * nw, v_new[m])

    return verlet_column


@functools.cache
def provot_column_func(dtype, uniform_rest: bool, has_pins: bool, v_in_place: bool, column: int):
    """``provot_column(xs, c, px, py, nw, nh, rest_length, rest_uniform, pinned, v_in, x_out, v_out)``: the
    Provot pass at a thread's ``column`` masses, as :func:`verlet_column_func` takes them (the interior form
    together where it applies, every result before any write), with :func:`provot_mass_func`'s arithmetic and
    writes (``v_in_place``)."""
    vec3 = vector_type(dtype)
    rows = wp.types.matrix(shape=(column, 3), dtype=dtype)
    write_mass = provot_write_func(dtype, True, v_in_place)
    edge, inner = (provot_step_func(dtype, has_pins, provot_mean_two_step_func(dtype, uniform_rest, has_pins, False,
                                                                               True, interior=interior), False, True)
                   for interior in (False, True))

    @wp.func
    def provot_column(xs: wp.array(dtype=vec3), c: int, px: int, py: int, nw: int, nh: int,
                      rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype), pinned: wp.array(dtype=wp.int32),
                      v_in: wp.array(dtype=vec3), x_out: wp.array(dtype=vec3), v_out: wp.array(dtype=vec3)):
        x_new = rows()
        delta = rows()
        if stencil_inside(px, py, nw, nh) and stencil_inside(px, py + wp.static(column - 1), nw, nh):
            for m in range(wp.static(column)):
                x, d = inner(xs, c + m * nw, nw, px, py + m, nw, nh, rest_length, rest_uniform, pinned)
                x_new[m] = x
                delta[m] = d
        else:
            for m in range(wp.static(column)):
                if py + m < nh:
                    x, d = edge(xs, c + m * nw, nw, px, py + m, nw, nh, rest_length, rest_uniform, pinned)
                    x_new[m] = x
                    delta[m] = d
        for m in range(wp.static(column)):
            if py + m < nh:
                write_mass(c + m * nw, x_new[m], delta[m], v_in, x_out, v_out)

    return provot_column
