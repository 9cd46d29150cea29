"""Reduced-order control with full-order guarantees (paper sections III-B to IV): the LMI algebra
(`lmi`), the designs and their certificates (`design`), the deflated Lyapunov function of the open
loop (`deflation`), the reduced observer certified on the augmented loop (`observer`), and the
in-simulation feedback."""
from warpsoft.control import lmi
from warpsoft.control.deflation import DeflatedLyapunov, deflated_lyapunov
from warpsoft.control.design import (Certificate, Controller, certify, choose_eps, closed_loop_stability,
                                     design_controller, lqr_gain, open_loop_decay)
from warpsoft.control.feedback import StateFeedback
from warpsoft.control.observer import (OutputFeedback, certify_output_feedback, check_observer, design_observer,
                                       kalman_observer)
from warpsoft.control.output_feedback import ObserverFeedback

__all__ = ["lmi", "DeflatedLyapunov", "deflated_lyapunov", "design_controller", "certify", "Controller", "Certificate", "choose_eps", "lqr_gain",
           "open_loop_decay", "closed_loop_stability", "StateFeedback", "OutputFeedback", "design_observer",
           "kalman_observer", "certify_output_feedback", "check_observer", "ObserverFeedback"]
