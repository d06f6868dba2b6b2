// Runs MirrorLimbHandSender against the API stubs (UnityApiStubs.cs) for a given time: a fake
// hand subsystem updates both hands at 90 Hz on the "main thread" while the sender's own thread
// sends at 60 Hz. Joint poses encode their Unity XRHandJointID so the receiver can check the
// OpenXR joint order:  position = (id, hand, seconds), rotation = identity.
//   mono SenderLoopDriver.exe HOST PORT TOKEN SECONDS

using System;
using System.Globalization;
using System.Reflection;
using System.Threading;
using MirrorLimb;
using UnityEngine;
using UnityEngine.XR.Hands;

public static class SenderLoopDriver
{
    static XRHand MakeHand(int hand, float t)
    {
        var joints = new XRHandJoint[26];
        for (int k = 0; k < 26; k++)
        {
            var id = (XRHandJointID)(k + 1);
            var pose = new Pose();
            pose.position.x = (float)id;
            pose.position.y = hand;
            pose.position.z = t;
            pose.rotation.w = 1f;
            joints[k] = new XRHandJoint { id = id, valid = true, pose = pose };
        }
        return new XRHand { isTracked = true, joints = joints };
    }

    public static int Main(string[] args)
    {
        var cfg = new MirrorLimbSenderConfig
        {
            host = args[0],
            port = int.Parse(args[1], CultureInfo.InvariantCulture),
            token = args[2],
        };
        double seconds = double.Parse(args[3], CultureInfo.InvariantCulture);
        var subsystem = new XRHandSubsystem { running = true };
        SubsystemManager.Instances.Add(subsystem);
        var sender = new MirrorLimbHandSender();
        MethodInfo update = typeof(MirrorLimbHandSender).GetMethod(
            "Update", BindingFlags.Instance | BindingFlags.NonPublic);
        sender.StartSending(cfg);
        var clock = System.Diagnostics.Stopwatch.StartNew();
        while (clock.Elapsed.TotalSeconds < seconds)
        {
            update.Invoke(sender, null);
            float t = (float)clock.Elapsed.TotalSeconds;
            subsystem.leftHand = MakeHand(0, t);
            subsystem.rightHand = MakeHand(1, t);
            subsystem.Raise(XRHandSubsystem.UpdateSuccessFlags.All, XRHandSubsystem.UpdateType.Dynamic);
            subsystem.Raise(XRHandSubsystem.UpdateSuccessFlags.All, XRHandSubsystem.UpdateType.BeforeRender);
            Thread.Sleep(11);
        }
        sender.StopSending();
        sender.StopSending();
        return 0;
    }
}
