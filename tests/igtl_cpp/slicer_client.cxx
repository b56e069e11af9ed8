// "3D Slicer" for the kneenav interop test, on the reference OpenIGTLink C++ library.
// Usage: slicer_client HOST PORT. Commands on stdin, one per line:
//   cmd TEXT            send STRING KneenavCommand TEXT, print every message received up to
//                       the KneenavStatus / KneenavError reply, then "end"
//   point GROUP NAME X Y Z   send a one-point POINT message (device Landmarks); like cmd, print
//                       what arrives up to the status / error reply (a landmark is answered)
//   tip X Y Z           send TRANSFORM StylusTipToReference (identity rotation)
//   quit
// Every received message is decoded with its CRC checked (see igtl_common.h).
#include <csignal>
#include <iostream>
#include <sstream>

#include "igtlClientSocket.h"
#include "igtlOSUtil.h"
#include "igtl_common.h"

static void Send(igtl::Socket* sock, igtl::MessageBase* m) {
  m->Pack();
  sock->Send(m->GetPackPointer(), m->GetPackSize());
}

// Print every message up to the KneenavStatus / KneenavError reply, then "end".
static bool PrintReplies(igtl::Socket* sock) {
  std::string type, device;
  for (;;) {
    if (!ReceiveAndPrint(sock, type, device)) {
      std::printf("closed\n");
      return false;
    }
    if (type == "STRING" && (device == "KneenavStatus" || device == "KneenavError")) break;
  }
  std::printf("end\n");
  return true;
}

int main(int argc, char** argv) {
  if (argc != 3) {
    std::fprintf(stderr, "usage: slicer_client HOST PORT\n");
    return 2;
  }
  std::signal(SIGPIPE, SIG_IGN);
  igtl::ClientSocket::Pointer sock = igtl::ClientSocket::New();
  if (sock->ConnectToServer(argv[1], std::atoi(argv[2])) != 0) {
    std::printf("cannot connect to %s:%s\n", argv[1], argv[2]);
    return 1;
  }
  sock->SetReceiveTimeout(60000);
  std::printf("connected\n");
  std::fflush(stdout);
  std::string line;
  while (std::getline(std::cin, line)) {
    std::istringstream in(line);
    std::string what;
    in >> what;
    if (what == "cmd") {
      std::string text = line.substr(4);
      igtl::StringMessage::Pointer s = igtl::StringMessage::New();
      s->SetDeviceName("KneenavCommand");
      s->SetString(text.c_str());
      Send(sock, s);
      if (!PrintReplies(sock)) return 1;
    } else if (what == "point") {
      std::string group, name;
      float x, y, z;
      in >> group >> name >> x >> y >> z;
      igtl::PointElement::Pointer e = igtl::PointElement::New();
      e->SetName(name.c_str());
      e->SetGroupName(group.c_str());
      e->SetPosition(x, y, z);
      e->SetRadius(1.0);
      e->SetRGBA(255, 0, 0, 255);
      e->SetOwner("");
      igtl::PointMessage::Pointer m = igtl::PointMessage::New();
      m->SetDeviceName("Landmarks");
      m->AddPointElement(e);
      Send(sock, m);
      if (!PrintReplies(sock)) return 1;
    } else if (what == "tip") {
      float x, y, z;
      in >> x >> y >> z;
      igtl::Matrix4x4 mat;
      igtl::IdentityMatrix(mat);
      mat[0][3] = x, mat[1][3] = y, mat[2][3] = z;
      igtl::TransformMessage::Pointer m = igtl::TransformMessage::New();
      m->SetDeviceName("StylusTipToReference");
      m->SetMatrix(mat);
      Send(sock, m);
      std::printf("sent\n");
    } else if (what == "quit") {
      break;
    } else {
      std::printf("unknown %s\n", what.c_str());
    }
    std::fflush(stdout);
  }
  sock->CloseSocket();
  return 0;
}
